# CartPole-v0 on the instruments (the paper's experiment, Fig. 2b / Fig. 3b):
# AWG70002A ch1 -> amplifier (~30 dB) -> MZM (V_pi ~4 V, quadrature) -> PD -> DPO72304SX CH1,
# AWG ch1 marker 1 -> scope CH2 (trigger). No feedback: an extreme learning machine.
#
# The addresses below are placeholders (TEST-NET-1). For the emulator, start
# `labrl emulate` and pass the two resource strings it prints:
#   labrl run lab_configs/cartpole_awg_osc.yaml \
#     --set backend.awg_osc.awg.resource=TCPIP0::127.0.0.1::<port>::SOCKET \
#     --set backend.awg_osc.scope.resource=TCPIP0::127.0.0.1::<port>::SOCKET
# Calibrate first on real instruments: labrl calibrate lab_configs/cartpole_awg_osc.yaml
name: cartpole-awg-osc
env:
  id: CartPole-v0
  kwargs: {sutton_barto_reward: true}
reservoir:
  nodes: 600
  node_interval_ns: 0.4     # theta: 10 AWG samples at 25 GS/s, 20 scope samples at 50 GS/s
  input_scale: 1.18         # mu in model units (the experiment's 0.50 on the AWG's scale)
  input_bias: 0.95          # b in model units (the experiment's 0.40)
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
    v_pi_v: 4.0               # nominal, used without a calibration file
    amplifier_gain_db: 30.0   # nominal
    calibration_file: null    # e.g. awg_osc_calibration.json from `labrl calibrate`
    guard_fraction: 0.15
    retries: 3
agent:
  alpha: 4.0e-4
  gamma: 0.995
  memory: 4000
  batch: 256
run:
  episodes: 300
  seed: 0
safety:
  max_awg_vpp: 0.5
