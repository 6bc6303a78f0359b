"""Simulated reservoirs (``sim``, ``dde``) and simulated instruments (``emulator``)."""
