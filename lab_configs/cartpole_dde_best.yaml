# CartPole-v0 on the paper's numerical model (Fig. 3a's reservoir,
# lab_configs/cartpole_dde.yaml: Table 2, kappa 0.9, mu 0.6, b 0.8) with the best
# readout settings measured in REPRODUCTION.md, "Beyond the paper" (chosen on seeds
# 0-9): a replay memory of 60,000 transitions (every step of a 300-episode run)
# instead of 4,000. Reward and Eq. (4) are the paper's.
name: cartpole-dde-best
env:
  kwargs: {sutton_barto_reward: true}
reservoir:
  input_scale: 0.6
  input_bias: 0.8
backend:
  kind: dde
agent:
  readout: paper
  update: sequential
  alpha: 4.0e-4
  gamma: 0.995
  memory: 60000
run:
  episodes: 300
