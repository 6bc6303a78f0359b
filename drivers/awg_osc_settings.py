"""The recipe section ``backend.awg_osc``: the settings of the AWG70002A, the DPO72304SX and
the ``awg-osc`` backend, validated as the instruments would.

``amplitude_vpp`` and ``awg.sample_rate_hz`` are validated against
:data:`labrl.instrument_limits.AWG_LIMITS` and ``amplitude_vpp`` against the
recipe's ``safety.max_awg_vpp`` (passed in the validation context), so
``labrl validate`` refuses what the instrument would
(:class:`drivers.awg_osc.AwgOscBackend` checks the amplitude again at ``open()``).
"""

from __future__ import annotations

import math

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from drivers.awg70002a import AMPLITUDE_VPP, OFF_VERIFY_TIMEOUT_S, SAMPLE_RATE_HZ


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Session(_Section):
    """The VISA session to one instrument."""

    resource: str = Field(description="VISA resource (VXI-11, HiSLIP or SOCKET)")
    visa_library: str = Field("@py", description='PyVISA library: "@py" (pyvisa-py) or "@ivi"')
    timeout_s: float = Field(2.0, gt=0, le=600, description="VISA I/O timeout, s")


class AwgSettings(_Session):
    """The AWG70002A."""

    resource: str = Field(
        "TCPIP0::192.0.2.10::inst0::INSTR", description="VISA resource (VXI-11, HiSLIP or SOCKET)"
    )
    channel: int = Field(1, ge=1, le=2, description="analog channel driving the amplifier")
    sample_rate_hz: float = Field(
        SAMPLE_RATE_HZ[1],
        ge=SAMPLE_RATE_HZ[0],
        le=SAMPLE_RATE_HZ[1],
        description=f"DAC rate, Sa/s (instrument: {SAMPLE_RATE_HZ[0]:g}-{SAMPLE_RATE_HZ[1]:g})",
    )
    waveform: str = Field("labrl_u", min_length=1, max_length=64, description="waveform-list name")
    run_timeout_s: float = Field(5.0, gt=0, le=600, description="wait for RUN to take effect, s")
    off_verify_timeout_s: float = Field(
        OFF_VERIFY_TIMEOUT_S,
        gt=0,
        le=600,
        description="at shutdown, wait this long for OUTPut<n>:STATe? to read back off, s",
    )


class ScopeSettings(_Session):
    """The DPO72304SX."""

    resource: str = Field(
        "TCPIP0::192.0.2.11::inst0::INSTR", description="VISA resource (VXI-11, HiSLIP or SOCKET)"
    )
    sample_rate_hz: float = Field(50e9, gt=0, le=1e11, description="sample rate, Sa/s")
    signal_channel: int = Field(1, ge=1, le=4, description="channel with the photodetector")
    trigger_channel: int = Field(2, ge=1, le=4, description="channel with AWG marker 1")
    trigger_level_v: float = Field(0.5, ge=-5, le=5, description="edge trigger level, V")
    signal_scale_v_per_div: float = Field(0.035, gt=0, le=1, description="signal V/div")
    signal_offset_v: float = Field(
        0.14, ge=-5, le=5, description="signal offset (screen centre), V"
    )
    trigger_scale_v_per_div: float = Field(0.2, gt=0, le=1, description="marker channel V/div")
    horizontal_position_pct: float = Field(
        0.0, ge=0, le=100, description="trigger position, % of the record before it"
    )
    record_length: int | None = Field(
        None, ge=100, description="samples per record (default: waveform + max_delay_ns)"
    )
    max_delay_ns: float = Field(
        40.0, gt=0, le=10_000, description="largest marker-to-signal delay searched, ns"
    )
    arm_timeout_s: float = Field(1.0, gt=0, le=600, description="wait for TRIGger:STATE READY, s")
    capture_timeout_s: float = Field(
        1.0, gt=0, le=600, description="wait for *OPC? after trigger, s"
    )
    poll_interval_s: float = Field(
        2e-4, ge=0, le=1, description="pause between TRIGger:STATE? polls while arming, s"
    )


class AwgOscSettings(_Section):
    """Recipe section ``backend.awg_osc``.

    Validated with ``context={"reservoir": ..., "safety": ...}`` (the recipe's
    sections): the sample rates must give whole samples per node interval and
    the amplitude must not exceed ``safety.max_awg_vpp``.
    """

    awg: AwgSettings = Field(default_factory=AwgSettings)
    scope: ScopeSettings = Field(default_factory=ScopeSettings)
    amplitude_vpp: float = Field(
        0.30,
        description=f"AWG amplitude, Vpp ({AMPLITUDE_VPP[0]}-{AMPLITUDE_VPP[1]} and "
        "<= safety.max_awg_vpp)",
    )
    v_pi_v: float = Field(4.0, gt=0, le=100, description="nominal MZM half-wave voltage, V")
    amplifier_gain_db: float = Field(30.0, ge=-20, le=60, description="nominal amplifier gain, dB")
    peak_volts: float = Field(
        0.28, gt=0, le=10, description="nominal detector V at full transmission"
    )
    dark_volts: float = Field(
        0.0, ge=-10, le=10, description="nominal detector V at zero transmission"
    )
    calibration_file: str | None = Field(
        None, description="JSON written by `labrl calibrate`; null: nominal values"
    )
    guard_fraction: float = Field(
        0.15, ge=0, lt=0.5, description="fraction of each node skipped at each end"
    )
    search_window: int = Field(
        6, ge=0, le=200, description="per-step start refinement, +- scope samples"
    )
    preamble_level: float = Field(0.35, gt=0, le=1, description="preamble chip level, AWG units")
    lead_samples: int = Field(
        32, ge=16, le=10_000, description="idle AWG samples before the preamble"
    )
    retries: int = Field(3, ge=0, le=100, description="retries of a step after a timeout/lost link")
    retry_delay_s: float = Field(0.5, ge=0, le=600, description="pause before a retry, s")
    max_trials: int = Field(
        64,
        ge=1,
        le=4096,
        description="most trials B multiplexed in one waveform and one capture "
        "(the instruments' waveform and record lengths limit it too)",
    )
    segment_guard_ns: float | None = Field(
        None,
        ge=0,
        le=1000,
        description="zero time between input segments, ns; null: measured at open from the "
        "detector's step response",
    )
    settle_noise_fraction: float = Field(
        0.5,
        gt=0,
        le=10,
        description="the guard ends where a full-scale step's residual is below this "
        "fraction of the node-state noise",
    )
    max_settle_ns: float = Field(
        8.0, gt=0, le=100, description="longest step-response settling time accepted, ns"
    )
    settle_repeats: int = Field(
        8, ge=2, le=1000, description="captures averaged to measure the step response"
    )
    trace_every: int = Field(
        0, ge=0, description="keep every N-th step's record and nodes in traces/ (0: off)"
    )

    @field_validator("amplitude_vpp")
    @classmethod
    def _amplitude_within_limits(cls, vpp: float, info: ValidationInfo) -> float:
        low, high = AMPLITUDE_VPP
        if not (math.isfinite(vpp) and low <= vpp <= high):
            raise PydanticCustomError(
                "awg_amplitude", f"refused: the AWG70002A's amplitude is {low:g} to {high:g} Vpp"
            )
        safety = (info.context or {}).get("safety")
        if safety is not None and vpp > safety.max_awg_vpp:
            raise PydanticCustomError(
                "awg_amplitude", f"refused: above safety.max_awg_vpp {safety.max_awg_vpp:g} Vpp"
            )
        return vpp

    @model_validator(mode="after")
    def _integral_samples(self, info: ValidationInfo) -> AwgOscSettings:
        reservoir = (info.context or {}).get("reservoir")
        if reservoir is None:
            return self
        theta_s = reservoir.node_interval_ns * 1e-9
        for what, rate in (
            ("awg.sample_rate_hz", self.awg.sample_rate_hz),
            ("scope.sample_rate_hz", self.scope.sample_rate_hz),
        ):
            n = theta_s * rate
            if round(n) < 1 or abs(n - round(n)) > 1e-6:
                raise ValueError(
                    f"{what} {rate:g} gives {n:g} samples per node interval "
                    f"({reservoir.node_interval_ns} ns); it must be a whole number >= 1"
                )
        if self.scope.signal_channel == self.scope.trigger_channel:
            raise ValueError("scope.signal_channel and scope.trigger_channel must differ")
        half_period = step_half_period(reservoir.node_interval_ns, self.max_settle_ns)
        if 2 * half_period > reservoir.nodes:
            raise ValueError(
                f"max_settle_ns {self.max_settle_ns:g} needs a step pattern of "
                f"{2 * half_period} nodes, more than the {reservoir.nodes} of one input"
            )
        return self


def step_half_period(node_interval_ns: float, max_settle_ns: float) -> int:
    """Nodes per half-period of the step pattern: the longest settling plus 4 plateau nodes."""
    return int(math.ceil(max_settle_ns / node_interval_ns)) + 4
