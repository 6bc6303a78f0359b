"""Benchmarks of labrl: ``labrl bench`` figures per backend, and the peer comparison.

``labrl bench`` finds each backend's ``figures(backend, quick)`` through the
entry-point group ``labrl.benchmarks`` (:mod:`labrl.bench` is the harness):

- :mod:`benchmarks.sim`: ``sim.*``, ``train.sim.*``, ``lockstep16.sim.*``;
- :mod:`benchmarks.dde`: ``dde.*``, ``train.dde.*``, ``lockstep16.dde.*``;
- :mod:`benchmarks.awg_osc`: ``awg_osc.*``, one step of the awg-osc backend
  against the instrument emulator (or a lab's instruments);
- :mod:`benchmarks.emulator`: ``emulator.step_ms``, the emulator alone;
- :mod:`benchmarks.training`: the training throughput both simulators use.

Scripts, run with ``python -m``: :mod:`benchmarks.peers` (labrl against
Stable-Baselines3 PPO and DQN) and :mod:`benchmarks.update_memory` (Eq. (4)
update time against the replay memory's size). Results: docs/benchmarks.md.
"""
