"""The emulator's instrument timing model: what each SCPI operation costs in wall time.

Without it (profile ``none``) the emulated instruments answer as fast as
this machine computes. A profile adds, per program message handled by a
server (:class:`~.transport.InstrumentServer`)::

    cost = message_latency_s                          every message
         + (bytes in + bytes out) / link_bytes_per_s  the message and its reply
         + the operation's own time (charged by the instrument model):
             WLISt:WAVeform:DATA / MARKer:DATA   awg_commit_s + samples * awg_commit_per_sample_s
             ACQuire:STATE ON                    scope_rearm_s until TRIGger:STATE? is READY
             CURVe?                              scope_record_s + points * scope_record_per_sample_s

The server answers (or, for a command, reads the next message) no earlier
than ``cost`` after the message arrived; the emulator's own computing time
counts towards it (it sleeps for what is left), so a profile's figures are
wall times and not added to the emulator's work. Costs grow with the bytes
moved and the samples handled, so a waveform of B input segments and its
record pay for their length.

The numbers are assumptions, set as docs/instrument_timing.md explains:
``paper`` so that a one-trial step costs about the 0.5 s per decision the
paper reports (Kanno & Uchida 2022, Methods), ``lan`` a well-tuned lab on
gigabit Ethernet.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class TimingProfile:
    """Per-operation costs of the emulated instruments (all >= 0; see the module docstring).

    Attributes:
        name: profile name (``none``, ``lan``, ``paper`` or a custom one).
        message_latency_s: each program message, s (a query's round trip, a command's parse).
        link_bytes_per_s: throughput of the link for the message and reply bytes, B/s
            (``math.inf``: free).
        awg_commit_s: fixed time for the AWG to take a waveform data write into play memory, s.
        awg_commit_per_sample_s: and per sample written, s.
        scope_rearm_s: from ``ACQuire:STATE ON`` until the scope is READY for a trigger, s.
        scope_record_s: fixed time to prepare a ``CURVe?`` reply, s.
        scope_record_per_sample_s: and per point, s.
    """

    name: str = "none"
    message_latency_s: float = 0.0
    link_bytes_per_s: float = math.inf
    awg_commit_s: float = 0.0
    awg_commit_per_sample_s: float = 0.0
    scope_rearm_s: float | None = None
    scope_record_s: float = 0.0
    scope_record_per_sample_s: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "name" or value is None:
                continue
            if not (value >= 0 and not math.isnan(value)):
                raise ValueError(f"timing {self.name}: {f.name} must be >= 0, got {value!r}")
        if not self.link_bytes_per_s > 0:
            raise ValueError(f"timing {self.name}: link_bytes_per_s must be > 0")

    @functools.cached_property
    def active(self) -> bool:
        """True when the profile adds any cost (asked for every message, so computed once)."""
        return self != TimingProfile(self.name)

    def transfer_s(self, n_bytes: int) -> float:
        """Time to move ``n_bytes`` over the link, s."""
        return 0.0 if math.isinf(self.link_bytes_per_s) else n_bytes / self.link_bytes_per_s

    def awg_commit(self, samples: int) -> float:
        """AWG time to commit a data write of ``samples`` samples, s."""
        if samples <= 0:
            return 0.0
        return self.awg_commit_s + samples * self.awg_commit_per_sample_s

    def scope_record(self, points: int) -> float:
        """Scope time to prepare a ``CURVe?`` reply of ``points`` points, s."""
        return self.scope_record_s + points * self.scope_record_per_sample_s


#: The profiles ``labrl emulate --timing`` and ``labrl bench --timing`` offer.
PROFILES: dict[str, TimingProfile] = {
    # today's behaviour: as fast as the emulator computes (arming time: EmulatorConfig's)
    "none": TimingProfile("none"),
    # a well-tuned lab on gigabit Ethernet (docs/instrument_timing.md, "lan")
    "lan": TimingProfile(
        "lan",
        message_latency_s=0.2e-3,
        link_bytes_per_s=100e6,
        awg_commit_s=10e-3,
        awg_commit_per_sample_s=1e-9,
        scope_rearm_s=5e-3,
        scope_record_s=5e-3,
        scope_record_per_sample_s=5e-9,
    ),
    # one trial per step costs about the paper's 0.5 s (docs/instrument_timing.md, "paper")
    "paper": TimingProfile(
        "paper",
        message_latency_s=2e-3,
        link_bytes_per_s=10e6,
        awg_commit_s=0.25,
        awg_commit_per_sample_s=10e-9,
        scope_rearm_s=0.1,
        scope_record_s=0.1,
        scope_record_per_sample_s=20e-9,
    ),
}


def timing_profile(name: str) -> TimingProfile:
    """The profile called ``name``.

    Raises:
        ValueError: no such profile (the message lists them).
    """
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(
            f"unknown timing profile {name!r}; expected one of {', '.join(PROFILES)}"
        ) from None
