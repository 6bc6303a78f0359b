"""labrl: online Q-learning with a photonic reservoir as the Q-function.

Kanno & Uchida, "Photonic reinforcement learning based on optoelectronic
reservoir computing", Sci. Rep. 12, 3720 (2022).
"""

__version__ = "0.1.0"
