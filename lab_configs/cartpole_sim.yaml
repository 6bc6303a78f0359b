# CartPole-v0 on the simulated no-feedback MZM extreme learning machine:
# the experiment of Fig. 3b (docs/training.md). This is also the packaged
# default that `labrl run` uses with no recipe.
name: cartpole-sim
env:
  id: CartPole-v0
  # train on 0 per step and -1 on failure; `return` stays steps balanced
  kwargs: {sutton_barto_reward: true}
reservoir:
  nodes: 600
  node_interval_ns: 0.4
  # the experiment's mu 0.50, b 0.40 (AWG-normalised units) in the model's
  # units: x2.37 (0.30 Vpp, 30 dB, V_pi 4 V; docs/training.md, units of mu and b)
  input_scale: 1.18
  input_bias: 0.95
backend:
  kind: sim
  sim:
    noise_std: 0.02          # measurement noise, fraction of peak transmission
    detector_bandwidth_hz: 12.0e9
    adc_bits: 8
agent:
  alpha: 4.0e-4
  gamma: 0.995
  memory: 4000
  batch: 256
run:
  episodes: 300
