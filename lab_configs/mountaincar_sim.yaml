# MountainCar-v0 on the simulated no-feedback MZM extreme learning machine:
# the experiment of Fig. 4b (the paper's hardware never reached -110).
name: mountaincar-sim
env:
  id: MountainCar-v0          # gymnasium's -1 per step, the standard score
reservoir:
  input_scale: 1.18           # experiment's mu 0.50 in model units
  input_bias: 0.95            # experiment's b 0.40 in model units
backend:
  kind: sim
agent:
  alpha: 1.0e-5
  gamma: 0.995
run:
  episodes: 1000
