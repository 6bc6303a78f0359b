"""The instruments' limits, one table that every layer reads.

The recipe validator (``safety.max_awg_vpp``, ``backend.awg_osc``), the
``awg-osc`` backend and the AWG70002A driver take their bounds from here, so
``labrl validate`` refuses what the instrument would refuse. Values are the
AWG70002A's direct-output (DC) amplitude range from its specification and the
DPO72304SX's acquisition limits.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AwgLimits:
    """AWG70000A-series channel limits (per model)."""

    amplitude_vpp: tuple[float, float]
    sample_rate_hz: tuple[float, float]


#: Per model: the channel amplitude range (Vpp) and the sample-rate range (Hz).
AWG_LIMITS: dict[str, AwgLimits] = {
    "AWG70001A": AwgLimits(amplitude_vpp=(0.25, 0.5), sample_rate_hz=(1.49e3, 50e9)),
    "AWG70002A": AwgLimits(amplitude_vpp=(0.25, 0.5), sample_rate_hz=(1.49e3, 25e9)),
}

#: The model labrl drives (Fig. 2b of the paper).
AWG_MODEL = "AWG70002A"


def awg_amplitude_vpp(model: str = AWG_MODEL) -> tuple[float, float]:
    """(low, high) channel amplitude of ``model``, Vpp."""
    return AWG_LIMITS[model].amplitude_vpp
