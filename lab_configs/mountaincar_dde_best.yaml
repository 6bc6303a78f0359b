# MountainCar-v0 on the paper's numerical model (Fig. 4a's reservoir,
# lab_configs/mountaincar_dde.yaml: Table 2, kappa 0.9, mu 0.6, b 0.8) with the best
# readout settings measured in REPRODUCTION.md, "Beyond the paper" (chosen on seeds
# 0-9): the readout on centred node states with a constant feature
# (agent.readout: centered, c measured at the start of the run) and Eq. (4) with a
# normalised step, alpha / (1 + ||x||^2) (NLMS), a learner that stops: alpha for
# 15,000 minibatches (about 105 episodes), then linearly to 0 at 35,000 (about
# episode 235), and greedy (epsilon 0) in the episodes after that. Reward, gamma,
# memory and the epsilon schedule until the stop are the paper's.
name: mountaincar-dde-best
env:
  id: MountainCar-v0
reservoir:
  input_scale: 0.6
  input_bias: 0.8
backend:
  kind: dde
agent:
  readout: centered
  update: sequential
  nlms: true
  alpha: 0.01
  alpha_hold: 15000
  alpha_zero_at: 35000
  greedy_when_stopped: true
  gamma: 0.995
run:
  episodes: 1000
