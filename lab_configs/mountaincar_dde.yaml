# MountainCar-v0 on the paper's numerical model, Eq. (5)-(6) with delayed
# feedback: Fig. 4a (100-episode average above -110 at episode
# 267). Table 2's other values are backend.dde's defaults.
name: mountaincar-dde
env:
  id: MountainCar-v0          # gymnasium's -1 per step, the standard score
reservoir:
  input_scale: 0.6            # mu (Table 2)
  input_bias: 0.8             # b
backend:
  kind: dde                   # backend.dde defaults: Table 2, kappa 0.9
agent:
  alpha: 1.0e-5
  gamma: 0.995
run:
  episodes: 1000
