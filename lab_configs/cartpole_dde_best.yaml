# CartPole-v0 on the paper's numerical model (Fig. 3a's reservoir,
# lab_configs/cartpole_dde.yaml: Table 2, kappa 0.9, mu 0.6, b 0.8) with the best
# readout settings measured in REPRODUCTION.md, "Beyond the paper" (all chosen on
# seeds 0-9; seeds 100-109 and 200-209 were run afterwards): a replay memory of
# 60,000 transitions (every step of a 300-episode run) instead of 4,000; alpha
# 1.4e-3, 3.5x the paper's, because the dde node states are smaller than the
# ELM's (||v||^2 about 65 against 220 on sim), so a step of Eq. (4) moves Q by
# about alpha ||v||^2 = 0.09, as the paper's alpha does on sim; and Eq. (4) from
# the 32nd stored transition on (episode 2) instead of the 256th (a minibatch's
# worth, episode ~12; minibatches are drawn with replacement); and a learner that
# stops: alpha for 16,000 minibatches (about episode 100), then linearly to 0 at
# 26,000 (about episode 150), and greedy (epsilon 0) in the episodes after that, so
# a solved policy is not forgotten; and epsilon decaying at k 0.06 per episode
# instead of the paper's 0.04 (epsilon about 0.31 instead of 0.46 at episode 20,
# 0.10 instead of 0.21 at episode 40), so fewer of episodes 21-40 fail on random
# actions (fifth pass). Reward and the form of Eq. (4) are the paper's.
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
  alpha: 1.4e-3
  gamma: 0.995
  memory: 60000
  learn_start: 32
  alpha_hold: 16000
  alpha_zero_at: 26000
  greedy_when_stopped: true
  epsilon_decay: 0.06
run:
  episodes: 300
