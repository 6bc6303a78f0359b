"""SCPI servers on loopback TCP that impersonate the experiment's two instruments.

A Tektronix AWG70002A (:mod:`.awg`) and a DPO72304SX (:mod:`.scope`), coupled
through the optical chain of the experiment (:mod:`.optical_bench`: AWG channel 1 ->
amplifier -> MZM -> photodetector -> scope CH1, marker 1 -> scope CH2), so
the ``awg-osc`` backend's drivers run end to end without hardware.

>>> from sim_backend.emulator import running_emulator
>>> with running_emulator() as emu:  # doctest: +SKIP
...     print(emu.awg_resource, emu.scope_resource)
TCPIP0::127.0.0.1::40123::SOCKET TCPIP0::127.0.0.1::40125::SOCKET

:class:`EmulatorConfig` fields (defaults: the experiment of Kanno & Uchida 2022, Fig. 2b):

- ``host`` (``"127.0.0.1"``), ``awg_port`` / ``scope_port`` (0: ephemeral).
- ``chain``: :class:`sim_backend.optics.OpticalChain` (30 dB, V_pi 4 V,
  quadrature bias, 0.28 mW, 12 GHz detector, 4 mV rms detector noise).
- ``cable_delay_ns`` (12.0): CH1's optical signal lags the marker on CH2.
- ``trigger_jitter_ps`` (20.0): rms jitter of each trigger.
- ``arming_time_s`` (1e-3): TRIGger:STATE? is ARMED this long after
  ``ACQuire:STATE ON``, then READY; earlier triggers are missed.
- ``seed`` (0): noise and jitter; None for fresh entropy.
- ``marker_high_v`` (1.0), ``scope_noise_v`` (0.5 mV rms on every input).
- ``block_timeout_s`` (0.5): an incoming block that stops short of its
  length and stays silent this long is discarded with error -161.
- ``awg_faults``, ``scope_faults``: :class:`FaultConfig` (all off).
- ``bench_faults``: :class:`BenchFaults` (stale waveform, no trigger, swapped
  channels; all off).
- ``timing``: a :class:`TimingProfile` or a profile name, ``"none"`` (as fast
  as the emulator computes), ``"lan"`` or ``"paper"`` (:mod:`.timing`); its
  ``scope_rearm_s`` replaces ``arming_time_s`` when given.
- ``awg_length_max`` (2e9): ``WLISt:WAVeform:LMAXimum?``;
  ``scope_record_max`` (1e7): the longest record the scope accepts.

Noise is reproducible: the generator restarts from ``seed`` whenever a client
connects to the scope while no other is connected, so two runs with the same
seeds against one emulator see the same noise.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field

from sim_backend.optics import OpticalChain

from .awg import LENGTH_MAX, AwgInstrument
from .faults import BenchFaults, FaultConfig
from .optical_bench import OpticalBench, Play
from .scope import RECORD_MAX, ScopeInstrument
from .timing import PROFILES, TimingProfile, timing_profile
from .transport import InstrumentServer

__all__ = [
    "PROFILES",
    "BenchFaults",
    "EmulatorConfig",
    "EmulatorHandle",
    "FaultConfig",
    "Play",
    "TimingProfile",
    "running_emulator",
    "start_emulator",
    "timing_profile",
]


@dataclass
class EmulatorConfig:
    """Settings of an emulated optical bench (see the module docstring for each field)."""

    host: str = "127.0.0.1"
    awg_port: int = 0
    scope_port: int = 0
    chain: OpticalChain = field(default_factory=OpticalChain)
    cable_delay_ns: float = 12.0
    trigger_jitter_ps: float = 20.0
    arming_time_s: float = 1e-3
    seed: int | None = 0
    marker_high_v: float = 1.0
    scope_noise_v: float = 0.5e-3
    block_timeout_s: float = 0.5
    awg_faults: FaultConfig = field(default_factory=FaultConfig)
    scope_faults: FaultConfig = field(default_factory=FaultConfig)
    bench_faults: BenchFaults = field(default_factory=BenchFaults)
    timing: TimingProfile | str = "none"
    awg_length_max: int = LENGTH_MAX
    scope_record_max: int = RECORD_MAX


@dataclass
class EmulatorHandle:
    """A running emulator: the two servers and their VISA resource strings.

    ``awg`` / ``scope`` are :class:`~.transport.InstrumentServer` objects: they
    have ``command_log``, ``faults`` (assignable), ``kill()``, ``revive()``,
    ``resource``, ``port``, and pass attribute reads through to the
    instrument model (``emu.awg.run_state``, ``emu.scope.record``).
    """

    config: EmulatorConfig
    optical_bench: OpticalBench
    awg: InstrumentServer
    scope: InstrumentServer

    @property
    def awg_resource(self) -> str:
        """``TCPIP0::<host>::<port>::SOCKET`` of the AWG."""
        return self.awg.resource

    @property
    def scope_resource(self) -> str:
        """``TCPIP0::<host>::<port>::SOCKET`` of the scope."""
        return self.scope.resource

    def close(self) -> None:
        """Stop both servers."""
        self.awg.close()
        self.scope.close()


def start_emulator(config: EmulatorConfig | None = None) -> EmulatorHandle:
    """Start both servers (call ``close()`` on the handle to stop them)."""
    # scipy's filters and the record kernel (numba) imported and compiled now, not
    # inside the first request's timeout (and not when `labrl` merely lists its commands)
    import scipy.signal  # noqa: F401

    from .record_kernel import warm_up

    cfg = config or EmulatorConfig()
    warm_up()
    timing = cfg.timing if isinstance(cfg.timing, TimingProfile) else timing_profile(cfg.timing)
    optical_bench = OpticalBench(
        cfg.chain,
        cable_delay_ns=cfg.cable_delay_ns,
        trigger_jitter_ps=cfg.trigger_jitter_ps,
        marker_high_v=cfg.marker_high_v,
        scope_noise_v=cfg.scope_noise_v,
        seed=cfg.seed,
        marker_wired=not cfg.bench_faults.no_trigger,
        swapped_channels=cfg.bench_faults.swapped_channels,
    )
    awg_model = AwgInstrument(
        optical_bench, cfg.awg_length_max, stale_waveform=cfg.bench_faults.stale_waveform
    )
    arming_s = cfg.arming_time_s if timing.scope_rearm_s is None else timing.scope_rearm_s
    scope_model = ScopeInstrument(
        optical_bench, arming_time_s=arming_s, record_max=cfg.scope_record_max
    )
    awg_model.timing = scope_model.timing = timing
    optical_bench.scope = scope_model
    awg = InstrumentServer(
        awg_model, cfg.host, cfg.awg_port, cfg.awg_faults, cfg.block_timeout_s, name="awg"
    )
    try:
        scope = InstrumentServer(
            scope_model,
            cfg.host,
            cfg.scope_port,
            cfg.scope_faults,
            cfg.block_timeout_s,
            name="scope",
        )
    except OSError:
        awg.close()
        raise
    scope.on_session = optical_bench.reseed
    return EmulatorHandle(cfg, optical_bench, awg, scope)


@contextlib.contextmanager
def running_emulator(config: EmulatorConfig | None = None) -> Iterator[EmulatorHandle]:
    """Context manager: both servers listen inside the block and are stopped after it."""
    handle = start_emulator(config)
    try:
        yield handle
    finally:
        handle.close()
