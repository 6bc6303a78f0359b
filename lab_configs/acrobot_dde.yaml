# Acrobot-v1 on the paper's numerical model, Eq. (5)-(6) with delayed feedback
# (the reservoir of lab_configs/mountaincar_dde.yaml: Table 2, kappa 0.9, mu 0.6,
# b 0.8), with the readout and learner of lab_configs/mountaincar_dde_best.yaml:
# centred node states with a constant feature and Eq. (4)'s NLMS step. Acrobot
# pays -1 per step until the tip swings above the bar, like MountainCar, and
# gymnasium counts it solved at a 100-episode average of -100 (500-step limit).
# Measured in REPRODUCTION.md, "Beyond the paper", "Other tasks".
name: acrobot-dde
env:
  id: Acrobot-v1              # gymnasium's -1 per step, the standard score
  # the observation space: cos, sin of both joint angles, then the two joint
  # velocities' limits, 4 pi and 9 pi rad/s
  obs_low: [-1.0, -1.0, -1.0, -1.0, -12.566371, -28.274334]
  obs_high: [1.0, 1.0, 1.0, 1.0, 12.566371, 28.274334]
reservoir:
  input_scale: 0.6            # mu (Table 2)
  input_bias: 0.8             # b
backend:
  kind: dde                   # backend.dde defaults: Table 2, kappa 0.9
agent:
  readout: centered
  update: sequential
  nlms: true
  alpha: 0.01
  gamma: 0.995
run:
  episodes: 500
