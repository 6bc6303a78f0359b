"""Pure parts of the awg-osc backend on synthetic traces: layout, start search, nodes, fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.awg_osc_settings import AwgOscSettings
from drivers.calibrate import fit_transfer
from drivers.calibration import Calibration, bias_drift_rad
from drivers.waveform import (
    BARKER13,
    Layout,
    extract_nodes,
    extract_segments,
    find_preamble,
    guard_samples,
    refine_start,
    segment_code_sums,
)
from labrl.errors import InputError, InstrumentError
from labrl.recipe import ReservoirSection

N, AWG_SPN, SCOPE_SPN = 600, 10, 20


def transfer(s):
    """Quadrature-biased cos^2 at the experiment's drive (V_pi 4 V, 30 dB, 0.30 Vpp)."""
    k = math.pi * 10 ** (30 / 20) * 0.30 / (4 * 4.0)
    return 0.28 * np.cos(k * np.asarray(s) - math.pi / 4) ** 2


def synthetic_record(lay: Layout, data: np.ndarray, start: int, rng, noise=0.004, length=16000):
    """Scope record (2 samples per AWG sample) with the waveform's preamble at ``start``."""
    wave = lay.base_samples().astype(np.float64)
    wave[lay.data_start : lay.data_start + lay.data_len] = data
    scope = np.repeat(wave, 2)  # zero-order hold at 50 GS/s
    rec = np.full(length, transfer(0.0))
    first = start - 2 * lay.lead  # where AWG sample 0 lands
    rec[first : first + scope.size] = transfer(scope)
    return rec + rng.normal(0, noise, length)


@pytest.fixture
def lay() -> Layout:
    return Layout.build(N, AWG_SPN, SCOPE_SPN, lead=32, preamble_level=0.35, granularity=2)


def test_layout_positions(lay):
    assert lay.preamble_len == 13 * AWG_SPN
    assert lay.data_start == 32 + 130
    assert lay.length % 2 == 0 and lay.length >= lay.data_start + lay.data_len + 32
    x = lay.base_samples()
    assert x.dtype == np.float32 and np.all(x[: lay.lead] == 0)
    assert np.allclose(x[lay.lead : lay.data_start : AWG_SPN], 0.35 * BARKER13)
    m = lay.markers()
    assert m[0] == 0 and m[lay.marker_edge - 1] == 0 and m[lay.marker_edge] == 64  # bit 6
    assert set(np.unique(m)) == {0, 64}


def test_layout_pads_to_min_length_and_granularity():
    lay = Layout.build(10, 10, 20, lead=32, min_length=4800, granularity=96)
    assert lay.length >= 4800 and lay.length % 96 == 0


def test_whole_record_search_finds_preamble_even_inverted(lay):
    rng = np.random.default_rng(0)
    rec = synthetic_record(lay, np.zeros(lay.data_len), 1234, rng)
    t = lay.preamble_template(None)
    start, score = find_preamble(rec, t, lay.template_offset)
    assert start == pytest.approx(1234, abs=1) and score > 0.8
    start, score = find_preamble(0.28 - rec, t, lay.template_offset)  # other slope
    assert start == pytest.approx(1234, abs=1) and score < -0.8


@pytest.mark.parametrize("true_start", [994, 1000, 1003, 1006])
def test_refine_start_within_window(lay, true_start):
    rng = np.random.default_rng(true_start)
    data = np.repeat(rng.uniform(-0.9, 0.9, N), AWG_SPN)
    rec = synthetic_record(lay, data, true_start, rng)
    t = lay.preamble_template(transfer)
    assert refine_start(rec, t, lay.template_offset, 1000, 6) == true_start


def test_refine_start_outside_record_is_an_error(lay):
    rec = np.zeros(500)
    with pytest.raises(InstrumentError, match="outside"):
        refine_start(rec, lay.preamble_template(transfer), lay.template_offset, 480, 6)


def test_nodes_recover_cos2_of_levels(lay):
    """Known node levels come back as cos^2 of the phase, within the noise."""
    rng = np.random.default_rng(7)
    s = rng.uniform(-0.9, 0.9, N)
    rec = synthetic_record(lay, np.repeat(s, AWG_SPN), 1500, rng, noise=0.004)
    start = refine_start(rec, lay.preamble_template(transfer), lay.template_offset, 1502, 6)
    assert start == 1500
    g = guard_samples(0.15, SCOPE_SPN)
    volts = extract_nodes(rec, start + lay.data_offset, N, SCOPE_SPN, g)
    v = volts / 0.28
    expected = transfer(s) / 0.28
    # mean of 14 samples of noise 0.004 V / 0.28 V: sigma about 0.004
    assert np.abs(v - expected).max() < 0.025
    assert np.sqrt(np.mean((v - expected) ** 2)) < 0.008


def test_extract_nodes_bounds():
    with pytest.raises(InstrumentError, match="record has"):
        extract_nodes(np.zeros(100), 10, 5, 20, 3)


def test_guard_samples():
    assert guard_samples(0.15, 20) == 3
    assert guard_samples(0.0, 20) == 0
    assert guard_samples(0.49, 20) == 9  # at least two samples kept


def test_fit_transfer_recovers_vpi_and_bias():
    rng = np.random.default_rng(3)
    s = np.linspace(-1, 1, 25)
    k_true, phi_true = 1.7, -0.65
    y = 0.01 + 0.3 * np.cos(k_true * s + phi_true) ** 2 + rng.normal(0, 5e-4, s.size)
    dark, peak, k, phi, rms = fit_transfer(s, y, k0=1.86)
    assert k == pytest.approx(k_true, rel=0.01)
    assert phi == pytest.approx(phi_true, abs=0.01)
    assert peak == pytest.approx(0.3, rel=0.01) and dark == pytest.approx(0.01, abs=2e-3)
    assert rms < 1e-3


def test_bias_drift_wraps():
    assert bias_drift_rad(-math.pi / 4) == pytest.approx(0.0)
    assert bias_drift_rad(-math.pi / 4 + math.pi) == pytest.approx(0.0, abs=1e-12)
    assert bias_drift_rad(-0.5) == pytest.approx(-0.5 + math.pi / 4)


def test_calibration_round_trip(tmp_path):
    cal = Calibration(4.1, 30.0, -0.8, 0.27, 0.001, 612, {"a": 1}, 1e-3, "t", "awg", "scope")
    path = cal.save(tmp_path / "cal.json")
    assert Calibration.load(path) == cal
    with pytest.raises(InputError, match="not found"):
        Calibration.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="unreadable"):
        Calibration.load(tmp_path / "bad.json")


def test_settings_require_whole_samples_per_node():
    res = ReservoirSection(node_interval_ns=0.41)
    with pytest.raises(ValueError, match="whole number"):
        AwgOscSettings.model_validate({}, context={"reservoir": res})
    AwgOscSettings.model_validate({}, context={"reservoir": ReservoirSection()})
    with pytest.raises(ValueError, match="must differ"):
        AwgOscSettings.model_validate(
            {"scope": {"signal_channel": 2}}, context={"reservoir": ReservoirSection()}
        )


def test_extract_segments_is_extract_nodes_per_segment():
    record = np.random.default_rng(0).normal(size=5000)
    got = extract_segments(record, 37, 1100, 4, 50, 20, 3)
    want = np.stack([extract_nodes(record, 37 + i * 1100, 50, 20, 3) for i in range(4)])
    assert np.array_equal(got, want)
    with pytest.raises(InstrumentError, match="record has"):
        extract_segments(record, 37, 1100, 5, 50, 20, 3)  # the fifth segment runs past the end


@pytest.mark.parametrize(("dtype", "spn"), [(np.int8, 20), (np.int16, 20), (np.int16, 300)])
def test_segment_sums_are_exact_sums_of_each_nodes_codes(dtype, spn):
    """Each node's central codes summed exactly (int64): 1- and 2-byte codes through a float32
    product, and in int64 where the sums could pass 2^24 (2-byte codes, 300 samples)."""
    info = np.iinfo(dtype)
    rng = np.random.default_rng(2)
    stride = 55 * spn
    record = rng.integers(info.min, info.max + 1, 37 + 7 * stride).astype(dtype)
    record[37 : 37 + 2 * spn] = info.min  # extreme codes: the sums' bounds must hold
    got = segment_code_sums(record, 37, stride, 7, 50, spn, 3)
    want = np.stack([[record[37 + i * stride + k * spn + 3 : 37 + i * stride + (k + 1) * spn - 3]
                      .astype(np.int64).sum() for k in range(50)] for i in range(7)])  # fmt: skip
    assert got.dtype == np.int64 and np.array_equal(got, want)
    with pytest.raises(InstrumentError, match="record has"):
        segment_code_sums(record, 37, stride, 8, 50, spn, 3)
    with pytest.raises(TypeError, match="integer ADC codes"):
        segment_code_sums(record.astype(np.float64), 37, stride, 7, 50, spn, 3)


def test_nodes_from_codes_are_the_nodes_of_the_volts(emu):
    """The backend sums each node's codes on the node grid: the node states it took from the
    record in volts, bit for bit, for one segment and for several."""
    from tests.test_awg_osc_backend import make_backend

    backend = make_backend(emu)
    backend.open()
    rng = np.random.default_rng(3)
    for rows in (1, 3):
        backend.respond_batch(rng.uniform(-1, 1, (rows, N)))
        codes, _ = backend._last_codes
        volts = backend.last_record
        assert codes.dtype.kind == "i" and volts.dtype == np.float64
        assert backend.node_grid() is not None
        assert np.array_equal(backend.nodes_from_codes(codes, rows),
                              backend.nodes_from_record(volts, rows))  # fmt: skip
    backend.close()
    assert np.array_equal(backend.last_record, volts)  # kept with its scaling after close
