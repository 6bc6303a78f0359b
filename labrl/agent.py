"""The linear Q readout, Eq. (3)-(4), and the epsilon-greedy schedule (Methods).

Only the readout is trained: ``Q(s_n, a) = w_a . x(v_n)`` with one weight
vector per action over the features x of the reservoir's node states v_n
(:mod:`labrl.features`; the paper's readout is x = v, N weights per action).
Beyond Eq. (4) the learner can take the max term from target weights or by
Double Q and normalise its step (NLMS), :func:`labrl.update_kernel.general_update`.
:class:`Readouts` trains the readouts of B lockstep trials in one compiled
call per step; :class:`LinearQAgent` is one readout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from labrl.features import NodeFeatures, apply_features
from labrl.least_squares import LeastSquaresLearner, LeastSquaresSettings
from labrl.recipe_steps import ReturnStop
from labrl.replay import ReplayBank, ReplayMemory
from labrl.update_choice import FasterUpdate, group_updates
from labrl.update_kernel import (
    MAX_FROM,
    all_finite,
    mean_update,
    options,
    sequential_update_many,
)


def epsilon_at(episode: int, epsilon_min: float, decay: float) -> float:
    """eps = eps0 + (1 - eps0) exp(-k n_ep), with ``episode`` n_ep counted from 0."""
    return epsilon_min + (1.0 - epsilon_min) * math.exp(-decay * episode)


def initial_weights(
    rng: np.random.Generator, n_actions: int, n_nodes: int, scale: float = 0.1
) -> np.ndarray:
    """Readout weights uniform in [-scale, scale] (Methods: [-0.1, 0.1]), float32 (A, N)."""
    return rng.uniform(-scale, scale, size=(n_actions, n_nodes)).astype(np.float32)


class LinearQAgent:
    """Linear readout over node features, trained by Eq. (4) with experience replay.

    Args:
        weights: (A, F) readout, one row w_a per action, F = features.n_features(N);
            updated in place.
        alpha, gamma: Eq. (4)'s step size and discount.
        rng: generator for exploration and minibatch sampling.
        update: "sequential" (Eq. (4) per sample, the paper's) or "mean" (paper's
            readout and max term only).
        features: the feature map x(v); default the paper's x = v.
        target: where the max term of Eq. (4) takes its weights: "live" (Eq. (4)),
            "target" (weights w~ copied from the live ones every ``target_every``
            minibatches) or "double" (argmax by the live weights, value by w~).
        target_every: K, minibatches between refreshes of w~ (before minibatch 0, K, 2K...).
        nlms: normalised step alpha / (nlms_eps + ||x||^2).
        nlms_eps: NLMS regulariser, in the units of ||x||^2.
        least_squares: with update "least_squares", what :mod:`labrl.least_squares` solves.
        alpha_decay: tau > 0: the step after n minibatches is alpha / (1 + n / tau); 0: alpha.
        alpha_zero_at: T > 0: the step is alpha for the first ``alpha_hold`` H minibatches,
            falls to 0 at T and stays 0: with f = min(max(n - H, 0) / (T - H), 1),
            ``alpha_shape`` "linear": alpha (1 - f); "cosine": alpha (1 + cos(pi f)) / 2;
            0: no such schedule.
        return_stop: with ``alpha_zero_at``, the rule that starts the fall from the training
            returns (:class:`~labrl.recipe_steps.ReturnStop`, fed by the loop): alpha until
            it fires at n0, then the fall over T - H minibatches from n0; None: from H.
        _opts, _row: set by :class:`Readouts` (its kernel options and this trial's row);
            None: the agent's own (w~, minibatch count, c and s), for one trial.
    """

    def __init__(
        self,
        weights: np.ndarray,
        alpha: float,
        gamma: float,
        rng: np.random.Generator,
        update: str = "sequential",
        features: NodeFeatures | None = None,
        target: str = "live",
        target_every: int = 1,
        nlms: bool = False,
        nlms_eps: float = 1.0,
        least_squares: LeastSquaresSettings | None = None,
        alpha_decay: int = 0,
        alpha_zero_at: int = 0,
        alpha_shape: str = "linear",
        alpha_hold: int = 0,
        return_stop: ReturnStop | None = None,
        *,
        _opts: tuple | None = None,
        _row: int = 0,
    ):
        self.weights = np.ascontiguousarray(weights, dtype=np.float32)
        self.n_actions, n_feat = self.weights.shape
        self.features = NodeFeatures() if features is None else features
        self.n_nodes = n_feat - int(self.features.bias)
        self.features.n_features(self.n_nodes)  # checks c and s against N
        if target not in MAX_FROM:
            raise ValueError(f"target must be one of {sorted(MAX_FROM)}, got {target!r}")
        if update not in ("sequential", "mean", "least_squares"):
            raise ValueError(
                f"update must be 'sequential', 'mean' or 'least_squares', got {update!r}"
            )
        if (update == "least_squares") != (least_squares is not None):
            raise ValueError("update 'least_squares' and its settings go together")
        self.solver = None if least_squares is None else LeastSquaresLearner(least_squares)
        self.alpha, self.gamma, self.alpha_decay = alpha, gamma, alpha_decay
        if alpha_shape not in ("linear", "cosine"):
            raise ValueError(f"alpha_shape must be 'linear' or 'cosine', got {alpha_shape!r}")
        if alpha_zero_at and not 0 <= alpha_hold < alpha_zero_at:
            raise ValueError(f"alpha_hold ({alpha_hold}) must be below alpha_zero_at")
        self.alpha_zero_at, self.alpha_hold = alpha_zero_at, alpha_hold
        self.alpha_shape = alpha_shape
        self.return_stop = return_stop
        self.rng = rng
        self.update_rule = update
        self.target, self.target_every = target, target_every
        self.nlms, self.nlms_eps = nlms, nlms_eps
        if update == "mean" and (target != "live" or nlms or not self.features.is_identity):
            raise ValueError("update 'mean' supports only the paper's readout and max term")
        if _opts is None:
            c, s = self.features.kernel_arrays(self.n_nodes)
            _opts = options(self.weights[None], center=c[None].copy(), scale=s[None].copy(),
                            bias=self.features.bias, max_from=target, target_every=target_every,
                            nlms=nlms, nlms_eps=nlms_eps)  # fmt: skip
            plain = target == "live" and not nlms and self.features.is_identity
            _opts = (plain, *_opts[1:])  # plain: the fused Eq. (4) kernels
            if target != "live":
                _opts[1][0] = self.weights
        self._opts, self._row = _opts, _row
        self._identity = self.features.is_identity
        self._x = np.empty(self.weights.shape[1], np.float32)  # x(v) of the step being acted on
        self._scratch = np.zeros_like(self.weights)
        self._one = np.zeros(1, dtype=np.int64)

    @property
    def target_weights(self) -> np.ndarray | None:
        """w~ (A, F) of the max term, None with the live max (Eq. (4))."""
        return None if self.target == "live" else self._opts[1][self._row]

    @property
    def updates(self) -> int:
        """Minibatches of Eq. (4) applied so far."""
        return int(self._opts[2][self._row])

    @property
    def varying_step(self) -> bool:
        """Whether the step depends on the minibatch count (a decay or a schedule to 0)."""
        return bool(self.alpha_decay or self.alpha_zero_at)

    def _fall(self) -> tuple[int, int] | None:
        """(start, end) of the fall to 0 in minibatches: (H, T), or (n0, n0 + T - H) once
        :attr:`return_stop` has fired; None: no fall (yet)."""
        if not self.alpha_zero_at:
            return None
        if self.return_stop is None:
            return self.alpha_hold, self.alpha_zero_at
        n0 = self.return_stop.fall_from
        return None if n0 is None else (n0, n0 + self.alpha_zero_at - self.alpha_hold)

    @property
    def stopped(self) -> bool:
        """Whether a step that falls to 0 (``alpha_zero_at``) has reached it."""
        fall = self._fall()
        return fall is not None and self.updates >= fall[1]

    def step_size(self) -> float:
        """The step after n = :attr:`updates` minibatches: with ``alpha_zero_at`` T and
        ``alpha_hold`` H, alpha (1 - f) (linear) or alpha (1 + cos(pi f)) / 2 (cosine),
        f = min(max(n - H, 0) / (T - H), 1) (H, T shifted to n0, n0 + T - H by
        :attr:`return_stop`, alpha until it fires); with ``alpha_decay`` tau,
        alpha / (1 + n / tau); else alpha."""
        if self.alpha_zero_at:
            fall = self._fall()
            if fall is None:
                return self.alpha
            hold, end = fall
            f = min(max(self.updates - hold, 0) / (end - hold), 1.0)
            if self.alpha_shape == "linear":
                return self.alpha * (1.0 - f)
            return self.alpha * 0.5 * (1.0 + math.cos(math.pi * f))
        if self.alpha_decay:
            return self.alpha / (1.0 + self.updates / self.alpha_decay)
        return self.alpha

    def _features_of(self, v: np.ndarray) -> np.ndarray:
        """x(v) with the kernel's own centre and scale rows (no allocation per step)."""
        if self._identity:
            return v
        t = self._row
        apply_features(np.asarray(v, np.float32), self._opts[4][t], self._opts[5][t],
                       self.features.bias, self._x)  # fmt: skip
        return self._x

    def q_values(self, v: np.ndarray) -> np.ndarray:
        """Eq. (3): Q(s, a) = w_a . x(v) for every action."""
        return self.weights @ self._features_of(v)

    def act(self, v: np.ndarray, epsilon: float) -> int:
        """Epsilon-greedy action: random with probability epsilon, else argmax_a Q."""
        if epsilon > 0.0 and self.rng.random() < epsilon:
            return int(self.rng.integers(self.n_actions))
        return int(np.argmax(self.q_values(v)))

    def learn(self, memory: ReplayMemory, batch: int) -> bool:
        """One minibatch of Eq. (4) from ``memory``; False if the weights diverged.

        Only for an agent built alone (a :class:`Readouts`' agents learn through it).
        """
        if self._opts[2].shape[0] != 1:
            raise RuntimeError("an agent of a Readouts group learns through Readouts.learn")
        if self.solver is not None:
            return self._solve(memory)
        index = memory.sample_indices(self.rng, batch)
        step = self.step_size()
        if self.update_rule == "sequential":
            # the compiled call Readouts makes for B trials, with one trial
            sequential_update_many(self.weights[None], memory.arrays(), index[None], self._one,
                                   step, self.gamma, self._opts)  # fmt: skip
        else:
            self._mean_minibatch(memory, index)
        return all_finite(self.weights)

    def _mean_minibatch(self, memory: ReplayMemory, index: np.ndarray) -> None:
        """``update: mean`` over the minibatch ``index``, counted for the step schedule (the
        fused kernels count their own); a stopped step (0) does not call the kernel."""
        step = self.step_size()
        if step:
            mean_update(self.weights, memory.trial_arrays(), index, step, self.gamma,
                        self._opts[-1][self._row], self._scratch)  # fmt: skip
        self._opts[2][self._row] += 1

    def episode_end(self, episode_return: float) -> None:
        """A counted training episode's return, for :attr:`return_stop` (if any)."""
        if self.return_stop is not None:
            self.return_stop.episode_end(episode_return, self.updates)

    def _solve(self, memory: ReplayMemory) -> bool:
        """The least-squares readout's turn (:mod:`labrl.least_squares`); False if diverged."""
        t = self._row
        self.solver.learn(memory, self.weights, self.gamma, self._opts[4][t], self._opts[5][t],
                          self.features.bias)  # fmt: skip
        return all_finite(self.weights)

    def learner_state(self) -> dict[str, Any]:
        """What ``--resume`` needs beyond the weights: the minibatch count, w~ and the features."""
        state: dict[str, Any] = {"updates": self.updates, "features": self.features.state()}
        if self.target != "live":
            state["target_weights"] = self.target_weights
        if self.solver is not None:
            state["least_squares"] = self.solver.state()
        if self.return_stop is not None:
            state["return_stop"] = self.return_stop.state()
        return state

    def load_learner_state(self, state: dict[str, Any] | None) -> None:
        """Restore what :meth:`learner_state` returned (None: a state without it, no-op)."""
        if state is None:
            return
        self._opts[2][self._row] = int(state["updates"])
        if "features" in state:
            features = NodeFeatures.from_state(state["features"])
            if features.bias != self.features.bias or (self._opts[0] and not features.is_identity):
                raise ValueError("the saved features do not fit this readout (bias, or x = v)")
            c, s = features.kernel_arrays(self.n_nodes)
            self._opts[4][self._row] = c
            self._opts[5][self._row] = s
            self.features = features
            self._identity = features.is_identity
        if self.target != "live":
            self._opts[1][self._row] = state["target_weights"]
        if self.solver is not None and "least_squares" in state:
            self.solver.load_state(state["least_squares"])
        if self.return_stop is not None and "return_stop" in state:
            self.return_stop.load_state(state["return_stop"])


class Readouts:
    """The readouts and replay memories of B trials, trained together by Eq. (4).

    ``agents[i]`` acts for trial i; its weights are row i of ``weights``
    (B, A, F) and its memory ``memories[i]`` is row i of one
    :class:`~labrl.replay.ReplayBank`, so one compiled call updates every
    trial that learns. Trial i samples its minibatch from its own agent's
    generator and runs the same kernel as a single readout, so it learns
    exactly as it would alone.

    Args:
        weights: (B, A, F) float32 initial readouts; updated in place.
        rngs: one generator per trial (exploration and minibatch sampling).
        alpha, gamma: Eq. (4)'s step size and discount.
        update: "sequential" (Eq. (4) per sample, the paper's) or "mean".
        capacity: replay memory per trial, transitions.
        batch: minibatch per step.
        features: one feature map for all trials, or one per trial (same ``bias``).
        target, target_every, nlms, nlms_eps, least_squares, alpha_decay, alpha_zero_at,
            alpha_shape, alpha_hold: as :class:`LinearQAgent`, for every trial.
        return_stop: as :class:`LinearQAgent`, one fresh copy per trial.
        node_levels: the values the backend's node states take (``node_levels``), so the
            memories store codes (:mod:`labrl.replay`); None: float32.
    """

    def __init__(
        self,
        weights: np.ndarray,
        rngs: Sequence[np.random.Generator],
        alpha: float,
        gamma: float,
        update: str,
        capacity: int,
        batch: int,
        features: NodeFeatures | Sequence[NodeFeatures] | None = None,
        target: str = "live",
        target_every: int = 1,
        nlms: bool = False,
        nlms_eps: float = 1.0,
        node_levels: np.ndarray | None = None,
        least_squares: LeastSquaresSettings | None = None,
        alpha_decay: int = 0,
        alpha_zero_at: int = 0,
        alpha_shape: str = "linear",
        alpha_hold: int = 0,
        return_stop: ReturnStop | None = None,
    ):
        self.weights = np.ascontiguousarray(weights, dtype=np.float32)
        n_trials, _, n_feat = self.weights.shape
        if features is None or isinstance(features, NodeFeatures):
            features = [features or NodeFeatures()] * n_trials
        if len(features) != n_trials or len({f.bias for f in features}) != 1:
            raise ValueError(f"Readouts: {n_trials} trials need as many features, one bias")
        bias = features[0].bias
        n_nodes = n_feat - int(bias)
        arrays = [f.kernel_arrays(n_nodes) for f in features]
        self.alpha, self.gamma, self.update_rule, self.batch = alpha, gamma, update, batch
        opts = options(
            self.weights, center=np.stack([c for c, _ in arrays]),
            scale=np.stack([s for _, s in arrays]), bias=bias, max_from=target,
            target_every=target_every, nlms=nlms, nlms_eps=nlms_eps,
        )  # fmt: skip
        plain = target == "live" and not nlms and all(f.is_identity for f in features)
        self._opts = (plain, *opts[1:])
        self.agents = [
            LinearQAgent(
                self.weights[i],
                alpha,
                gamma,
                rngs[i],
                update,
                features[i],
                target=target,
                target_every=target_every,
                nlms=nlms,
                nlms_eps=nlms_eps,
                least_squares=least_squares,
                alpha_decay=alpha_decay,
                alpha_zero_at=alpha_zero_at,
                alpha_shape=alpha_shape,
                alpha_hold=alpha_hold,
                return_stop=None if return_stop is None else return_stop.fresh(),
                _opts=self._opts,
                _row=i,
            )  # fmt: skip
            for i in range(n_trials)
        ]
        self.bank = ReplayBank(n_trials, capacity, n_nodes, node_levels)
        self.memories = self.bank.memories()
        self._index = np.zeros((n_trials, batch), dtype=np.int64)
        self._all = np.arange(n_trials, dtype=np.int64)
        self._faster: FasterUpdate | None = None  # the group update, chosen when two first learn
        self._stored_bits = 0  # bit length of a learner's stored transitions when last chosen

    def learn(self, trials: list[int]) -> list[int]:
        """One minibatch of Eq. (4) for each of ``trials`` (ascending); returns those whose
        weights became non-finite."""
        self._draw(trials)
        return self._update(trials)

    def learn_ahead(self, trials: list[int]) -> tuple[list[int], list[int]]:
        """:meth:`learn` while the newest transitions' v_{n+1} are still being measured
        (``ReplayMemory.add_pending``): every trial's minibatch is drawn now, and Eq. (4)
        runs now for each trial whose minibatch does not hold its pending transition.

        Returns (diverged, deferred): :meth:`learn_deferred` of ``deferred`` once the
        memories are complete. Each trial's weights end bit for bit as with :meth:`learn`
        after the whole transition was stored: the same draws, the same samples in
        the same order, only earlier.
        """
        if self.update_rule == "least_squares":  # the solver reads every stored transition
            return [], list(trials)
        self._draw(trials)
        ready, deferred = [], []
        for i in trials:
            pending = self.memories[i].pending
            (deferred if pending >= 0 and pending in self._index[i] else ready).append(i)
        return (self._update(ready) if ready else []), deferred

    def learn_deferred(self, trials: list[int]) -> list[int]:
        """Eq. (4) for the ``deferred`` trials of :meth:`learn_ahead`, their minibatches as
        drawn there; returns those whose weights became non-finite."""
        return self._update(trials)

    def _draw(self, trials: list[int]) -> None:
        """Each of ``trials``' minibatch, from its own agent's generator."""
        if self.update_rule == "least_squares":
            return
        for i in trials:
            self._index[i] = self.memories[i].sample_indices(self.agents[i].rng, self.batch)

    def _update(self, trials: list[int]) -> list[int]:
        """Eq. (4) over the drawn minibatches of ``trials`` (ascending); the diverged ones."""
        index, bank, w = self._index, self.bank, self.weights
        if self.update_rule == "least_squares":
            return [i for i in trials if not self.agents[i]._solve(self.memories[i])]
        if self.update_rule == "sequential":
            learners = self._all if len(trials) == len(self._all) else np.asarray(trials, np.int64)
            update = sequential_update_many
            if len(trials) > 1:
                # touching the rows first and numba's threads (NUMBA_NUM_THREADS; a sweep
                # worker gets its share of the cores) may each be faster: measured
                if self._faster is None:
                    self._faster = FasterUpdate(*group_updates())
                stored = len(self.memories[learners[0]]).bit_length()
                if stored != self._stored_bits:  # memories twice as full: caches hold less
                    self._stored_bits = stored
                    self._faster.measure_again()
                update = self._faster
            if self.agents[0].varying_step:  # each trial's step from its own minibatch count
                for i in learners:  # one trial per call: no threads to choose between
                    sequential_update_many(w, bank.arrays(), index, self._all[i : i + 1],
                                           self.agents[i].step_size(), self.gamma,
                                           self._opts)  # fmt: skip
            else:
                update(w, bank.arrays(), index, learners, self.alpha, self.gamma, self._opts)
        else:
            for i in trials:
                self.agents[i]._mean_minibatch(self.memories[i], index[i])
        return [i for i in trials if not all_finite(w[i])]
