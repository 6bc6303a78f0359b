"""How good a MountainCar-v0 policy must be to average -110: two hand-written references.

Usage: python reproduce/mountaincar_reference.py [EPISODES]

Plays gymnasium's MountainCar-v0 (seeded starts 0 .. EPISODES-1, default 1000)
with fixed policies, no learning, and prints each policy's mean return and
the range of its 100-episode averages:

- ``push with the velocity``: right if v >= 0 else left. It pumps energy
  on every swing, but its first push ignores where the car starts.
- ``linear boundary``: right if v - c (p + 0.52) >= 0 else left, c from a small
  grid (p in m, v in m/step). At v = 0 it pushes right when starting left of
  p = -0.52 and left otherwise, so the first swing is the shorter one.

The gap between the two is what separates the learned policies of
REPRODUCTION.md (about -120 at best) from the task's -110.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

LEFT, RIGHT = 0, 2


def play(policy, episodes: int) -> np.ndarray:
    """Returns of ``policy(position, velocity) -> action`` over seeded starts 0 .. episodes-1."""
    env = gym.make("MountainCar-v0")
    returns = np.empty(episodes)
    for i in range(episodes):
        (p, v), _ = env.reset(seed=i)
        total, done = 0.0, False
        while not done:  # gymnasium's 200-step time limit ends every episode
            (p, v), reward, terminated, truncated, _ = env.step(policy(p, v))
            total += reward
            done = terminated or truncated
        returns[i] = total
    env.close()
    return returns


def report(name: str, returns: np.ndarray) -> None:
    windows = np.convolve(returns, np.ones(100) / 100, mode="valid")
    print(
        f"{name:32s} mean {returns.mean():7.1f}   100-episode averages "
        f"{windows.min():7.1f} .. {windows.max():7.1f}"
    )


def main(episodes: int) -> None:
    report("push with the velocity", play(lambda p, v: RIGHT if v >= 0 else LEFT, episodes))
    for c in (0.003, 0.005, 0.01):
        returns = play(lambda p, v, c=c: RIGHT if v - c * (p + 0.52) >= 0 else LEFT, episodes)
        report(f"linear boundary, c = {c}", returns)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1000)
