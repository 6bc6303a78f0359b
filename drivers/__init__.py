"""Real instruments over PyVISA: Tektronix AWG70002A, DPO72304SX, and the ``awg-osc`` backend."""
