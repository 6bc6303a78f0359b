# CartPole-v0 on the simulated no-feedback MZM extreme learning machine (Fig. 3b's
# reservoir, lab_configs/cartpole_sim.yaml) with the best readout settings measured
# in REPRODUCTION.md, "Beyond the paper" (both chosen on seeds 0-9; seeds 100-109
# and 200-209 were run afterwards): a replay memory of 60,000 transitions, every
# step of a 300-episode run (the paper's 4,000 holds 20 full episodes, so once a
# run balances for 20 episodes no failure is left to learn from and the readout
# forgets), and Eq. (4) from the 32nd stored transition on (episode 2) instead of
# the 256th (a minibatch's worth, episode ~12; minibatches are drawn with
# replacement). Reservoir, reward, alpha and Eq. (4) are the paper's.
name: cartpole-sim-best
env:
  id: CartPole-v0
  kwargs: {sutton_barto_reward: true}
reservoir:
  nodes: 600
  node_interval_ns: 0.4
  input_scale: 1.18
  input_bias: 0.95
backend:
  kind: sim
  sim:
    noise_std: 0.02
    detector_bandwidth_hz: 12.0e9
    adc_bits: 8
agent:
  readout: paper
  update: sequential
  alpha: 4.0e-4
  gamma: 0.995
  memory: 60000
  batch: 256
  learn_start: 32
run:
  episodes: 300
