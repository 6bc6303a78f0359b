# CartPole-v1 (500-step episodes, solved at a 100-episode average of 475) on the
# paper's numerical model with the settings lab_configs/cartpole_dde_best.yaml had
# before its second pass (alpha 4e-4, the default learn_start), but for the task: Fig. 3a's reservoir (Table 2, kappa 0.9, mu 0.6, b 0.8), the paper's
# readout and Eq. (4), the failure reward, a replay memory of 60,000 transitions.
# The encoder keeps CartPole's bounds (labrl/encoding.py): v1 fails at the same
# 2.4 and 12 degrees as v0. Measured in REPRODUCTION.md, "Beyond the paper",
# "Other tasks".
name: cartpole-v1-dde
env:
  id: CartPole-v1
  # train on 0 per step and -1 on failure; `return` stays steps balanced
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
