"""The scope's sample noise drawn ahead of the acquisition: the same values, sooner.

A record's noise is a function of (acquisition seed, channel, length); the
emulator draws the next acquisition's on a worker thread while the client
computes. Records must not change by a bit for it: compared here, capture by
capture over real loopback TCP, with an emulator that draws every record's
noise on the spot.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.awg_osc import AwgOscBackend
from labrl.recipe import validate_recipe
from sim_backend.emulator import EmulatorConfig, running_emulator
from sim_backend.emulator.noise import NoiseAhead, record_noise
from sim_backend.emulator.scope import ScopeInstrument


def test_take_gives_the_scheduled_draws_or_draws_them_now():
    ahead = NoiseAhead(idle_exit_s=0.2)
    ahead.schedule((11, 1, 5000))
    got = ahead.take((11, 1, 5000))
    assert np.array_equal(got, record_noise(11, 1, 5000)) and got.dtype == np.float32
    # a prediction that did not come true: the asked-for draws all the same
    ahead.schedule((12, 1, 5000))
    other = ahead.take((13, 1, 4000))
    assert np.array_equal(other, record_noise(13, 1, 4000))
    assert ahead.hits + ahead.misses == 2
    assert not np.array_equal(record_noise(11, 1, 100), record_noise(11, 2, 100))  # per channel


def test_the_worker_draws_ahead_then_ends_when_idle():
    ahead = NoiseAhead(idle_exit_s=0.05)
    ahead.schedule((3, 1, 200_000))
    worker = ahead._thread
    assert worker is not None
    for _ in range(200):  # the draws are ready before they are asked for
        if ahead._ready is not None:
            break
        time.sleep(0.01)
    assert ahead._ready is not None and ahead._ready[0] == (3, 1, 200_000)
    assert np.array_equal(ahead.take((3, 1, 200_000)), record_noise(3, 1, 200_000))
    assert ahead.hits == 1 and ahead.misses == 0
    worker.join(timeout=2.0)
    assert not worker.is_alive() and ahead._thread is None  # ended after idle_exit_s


def _backend(emu) -> AwgOscBackend:
    awg_osc = {
        "awg": {"resource": emu.awg_resource, "timeout_s": 1.0},
        "scope": {"resource": emu.scope_resource, "timeout_s": 1.0},
    }
    recipe = validate_recipe(
        {"name": "test-noise", "backend": {"kind": "awg-osc", "awg_osc": awg_osc}}, "<test>"
    )
    backend = AwgOscBackend.from_recipe(recipe, np.random.default_rng(0))
    backend.warn_nominal = False
    return backend


def _records(monkeypatch: pytest.MonkeyPatch | None, steps: int) -> tuple[list, NoiseAhead]:
    """Records of ``steps`` three-trial round trips against an emulator of seed 5."""
    if monkeypatch is not None:  # every record's noise drawn when CURVe? asks for it
        monkeypatch.setattr(ScopeInstrument, "_draw_next_noise_ahead", lambda self: None)
    with running_emulator(EmulatorConfig(seed=5)) as emu, _backend(emu) as backend:
        U = np.random.default_rng(2).uniform(-1, 1, (steps, 3, backend.n_nodes))
        records = []
        for u in U:
            backend.respond_batch(u)
            records.append(backend.last_record.copy())
        return records, emu.scope.noise_ahead


def test_records_are_the_same_with_the_noise_drawn_ahead(monkeypatch):
    ahead_records, ahead = _records(None, 6)
    assert ahead.hits >= 4  # after the first records of the session, drawn ahead
    now_records, now = _records(monkeypatch, 6)
    assert now.hits == 0
    assert len(ahead_records) == len(now_records)
    for a, b in zip(ahead_records, now_records, strict=True):
        assert np.array_equal(a, b)


def test_the_scope_digitises_an_acquisition_before_curve_asks(monkeypatch):
    """As the instrument does, the record is digitised as the acquisition completes (on the
    scope's worker), while the client computes between ``start_batch`` and
    ``finish_batch``; ``CURVe?`` then only transfers it. The records are the same."""
    with running_emulator(EmulatorConfig(seed=5)) as emu, _backend(emu) as backend:
        U = np.random.default_rng(2).uniform(-1, 1, (4, 3, backend.n_nodes))
        ahead_records = []
        for u in U:
            pending = backend.start_batch(u)
            for _ in range(500):  # no CURVe? yet: the emulator's own time
                record = emu.scope.record
                if record is not None and record.cache.get(emu.scope.data_source) is not None:
                    break
                time.sleep(0.005)
            future = record.digitising[emu.scope.data_source]
            assert future.done() and record.cache[emu.scope.data_source] is future.result()
            backend.finish_batch(pending)
            ahead_records.append(backend.last_record.copy())
    monkeypatch.setattr(ScopeInstrument, "_digitise_ahead", lambda self, record, channel: None)
    with running_emulator(EmulatorConfig(seed=5)) as emu, _backend(emu) as backend:
        now_records = []
        for u in U:
            backend.respond_batch(u)
            assert not emu.scope.record.digitising  # digitised when CURVe? asked
            now_records.append(backend.last_record.copy())
    for a, b in zip(ahead_records, now_records, strict=True):
        assert np.array_equal(a, b)
