# MountainCar-v0 on the instruments (the paper's Fig. 4b): same optical chain as
# cartpole_awg_osc.yaml, MountainCar's learning rate. Addresses are placeholders;
# `labrl emulate` prints the resource strings to pass with --set (see the CartPole recipe).
name: mountaincar-awg-osc
env:
  id: MountainCar-v0
reservoir:
  nodes: 600
  node_interval_ns: 0.4
  input_scale: 1.18
  input_bias: 0.95
  mask_seed: 0
backend:
  kind: awg-osc
  awg_osc:
    awg:
      resource: "TCPIP0::192.0.2.10::inst0::INSTR"
      visa_library: "@py"
      timeout_s: 2.0
    scope:
      resource: "TCPIP0::192.0.2.11::inst0::INSTR"
      visa_library: "@py"
      timeout_s: 2.0
    amplitude_vpp: 0.30
    v_pi_v: 4.0
    amplifier_gain_db: 30.0
    calibration_file: null
    guard_fraction: 0.15
    retries: 3
agent:
  alpha: 1.0e-5
  gamma: 0.995
  memory: 4000
  batch: 256
run:
  episodes: 300
  seed: 0
safety:
  max_awg_vpp: 0.5
