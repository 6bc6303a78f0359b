# Acrobot-v1 on the simulated no-feedback MZM extreme learning machine (the
# reservoir of lab_configs/cartpole_sim.yaml, Fig. 3b's experiment in model units),
# with the readout and learner of lab_configs/mountaincar_dde_best.yaml: centred
# node states with a constant feature and Eq. (4)'s NLMS step. Acrobot pays -1
# per step until the tip swings above the bar, like MountainCar; gymnasium counts
# it solved at a 100-episode average of -100 (500-step limit).
# Measured in REPRODUCTION.md, "Beyond the paper", "Other tasks".
name: acrobot-sim
env:
  id: Acrobot-v1              # gymnasium's -1 per step, the standard score
  # the observation space: cos, sin of both joint angles, then the two joint
  # velocities' limits, 4 pi and 9 pi rad/s
  obs_low: [-1.0, -1.0, -1.0, -1.0, -12.566371, -28.274334]
  obs_high: [1.0, 1.0, 1.0, 1.0, 12.566371, 28.274334]
reservoir:
  nodes: 600
  node_interval_ns: 0.4
  input_scale: 1.18           # the experiment's mu 0.50 in model units
  input_bias: 0.95            # the experiment's b 0.40 in model units
backend:
  kind: sim
  sim:
    noise_std: 0.02
    detector_bandwidth_hz: 12.0e9
    adc_bits: 8
agent:
  readout: centered
  update: sequential
  nlms: true
  alpha: 0.01
  gamma: 0.995
run:
  episodes: 500
