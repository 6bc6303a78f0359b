# MountainCar-v0 on the paper's numerical model (Fig. 4a's reservoir,
# lab_configs/mountaincar_dde.yaml: Table 2, kappa 0.9, mu 0.6, b 0.8) with the best
# readout settings measured in REPRODUCTION.md, "Beyond the paper" (chosen on seeds
# 0-9): the readout on centred node states with a constant feature
# (agent.readout: centered, c measured at the start of the run) and Eq. (4) with a
# normalised step, alpha / (1 + ||x||^2) (NLMS), a learner that stops from its own
# training returns: alpha for at least 15,000 minibatches (about 80 episodes), then,
# at the first episode end where the mean return of the last 20 episodes is within
# 10 of its best 20-episode mean and that best is 20 above the first, linearly to 0
# over 20,000 minibatches, and greedy (epsilon 0) in the episodes after that; if the
# first 20 greedy episodes average more than 10 below that best, alpha again until
# the rule fires again (agent.stop_*; docs/training.md). Reward, gamma, memory and
# the epsilon schedule while learning are the paper's.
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
  stop_window: 20
  stop_margin: 10
  stop_gain: 20
  stop_retry: true
  gamma: 0.995
run:
  episodes: 1000
