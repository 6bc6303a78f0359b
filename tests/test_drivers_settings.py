"""The declarative settings of the drivers: validators, descriptors, docstrings (no instrument)."""

from __future__ import annotations

import re

import pytest

from drivers.awg70002a import AWG70002A, AwgChannel, marker_bytes
from drivers.dpo72304sx import DPO72304SX, ScopeChannel
from drivers.scpi import Control, ScpiInstrument, strict_discrete_set, strict_range
from labrl.errors import SafetyError

DRIVER_CLASSES = [AWG70002A, AwgChannel, DPO72304SX, ScopeChannel]

#: "Control ... (float, V, 0.25 to 0.5)." - PyMeasure's docstring convention (STYLE.md 2.3).
DOC_FORM = re.compile(
    r"^(Control|Get|Set|Measure) .+ \((int|float|str|bool), [^,()]+, [^()]+\)\.$", re.S
)


def descriptors():
    for cls in DRIVER_CLASSES:
        for name, attr in vars(cls).items():
            if isinstance(attr, Control):
                yield f"{cls.__name__}.{name}", attr


def test_there_are_descriptors():
    assert len(list(descriptors())) >= 30


@pytest.mark.parametrize(
    "name,attr", list(descriptors()), ids=lambda x: x if isinstance(x, str) else ""
)
def test_descriptor_docstring_form(name, attr):
    doc = " ".join((attr.__doc__ or "").split())
    assert DOC_FORM.match(doc), (
        f"{name}: docstring {doc!r} lacks 'Control ... (type, unit, range).'"
    )
    if attr.get_command is None:
        assert doc.startswith("Set"), name
    if attr.set_command is None:
        assert doc.startswith(("Get", "Measure")), name


def test_strict_range_names_value_bounds_unit():
    v = strict_range(0.25, 0.5, "Vpp")
    assert v(0.3, "amplitude") == 0.3
    with pytest.raises(ValueError, match=r"amplitude: 0.6 Vpp is out of range 0.25 to 0.5 Vpp"):
        v(0.6, "amplitude")
    for bad in (float("nan"), "0.3", True, None):
        with pytest.raises(ValueError):
            v(bad, "amplitude")
    i = strict_range(1, 10, "samples", integer=True)
    assert i(4.0) == 4 and isinstance(i(4.0), int)
    with pytest.raises(ValueError, match="not an integer"):
        i(4.5)


def test_strict_discrete_set_matches_scpi_forms():
    v = strict_discrete_set(["CONTinuous", "TRIGgered"])
    for given in ("TRIG", "trig", "TRIGGERED", "Triggered", "TRIGgered"):
        assert v(given) == "TRIGgered"
    with pytest.raises(ValueError, match=r"'TRIGG' is not one of CONTinuous or TRIGgered"):
        v("TRIGG")
    b = strict_discrete_set([True, False])
    assert b(True) is True
    with pytest.raises(ValueError):
        b(1)  # an int is not a bool: no silent conversion


def test_amplitude_limit_is_safety_error_without_connection():
    awg = AWG70002A("TCPIP0::127.0.0.1::1::SOCKET", max_vpp=0.4)
    # Not connected: a refused value must fail before any I/O is attempted.
    with pytest.raises(SafetyError, match="0.45 Vpp refused"):
        awg.ch1.amplitude_vpp = 0.45
    with pytest.raises(SafetyError):
        awg.ch1.amplitude_vpp = 0.2
    with pytest.raises(SafetyError):
        AWG70002A("TCPIP0::127.0.0.1::1::SOCKET", max_vpp=0.6)


def test_upload_refuses_out_of_range_samples_before_io():
    import numpy as np

    awg = AWG70002A("TCPIP0::127.0.0.1::1::SOCKET")
    with pytest.raises(ValueError, match="outside -1 to 1"):
        awg.upload_waveform("w", np.array([0.0, 1.5]))
    with pytest.raises(ValueError, match="outside -1 to 1"):
        awg.upload_waveform("w", np.array([0.0, np.nan]))


def test_marker_bytes():
    m = marker_bytes([0, 1, 1, 0], [1, 0, 1, 0])
    assert list(m) == [128, 64, 192, 0]


def test_close_is_safe_unopened_and_twice():
    inst = ScpiInstrument("TCPIP0::127.0.0.1::1::SOCKET")
    inst.close()
    inst.close()
    assert not inst.is_open
