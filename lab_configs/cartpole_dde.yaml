# CartPole-v0 on the paper's numerical model, Eq. (5)-(6) with delayed
# feedback: Fig. 3a. backend.dde holds Table 2's values by default
# (lowpass 12.5 GHz, highpass 0.625 MHz, delay 239.6 ns = T_m - theta,
# kappa 0.9, beta 1, phi0 -pi/4); override them with --set backend.dde.KEY=V.
name: cartpole-dde
env:                          # id: CartPole-v0 is the default
  # train on 0 per step and -1 on failure; `return` stays steps balanced
  kwargs: {sutton_barto_reward: true}
reservoir:
  input_scale: 0.6            # mu (Table 2)
  input_bias: 0.8             # b (Fig. 3a; b = 0 does not learn)
backend:
  kind: dde                   # backend.dde defaults: Table 2, kappa 0.9
agent:
  alpha: 4.0e-4
  gamma: 0.995
run:
  episodes: 300
