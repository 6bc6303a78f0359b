"""The reservoir backend interface and its registry (DESIGN.md, "ReservoirBackend").

A backend turns one masked input vector u (Eq. (1), shape ``(N,)``, in the
numerical model's units where the MZM phase is ``(pi/4) u``) into the N node
states v_n read from the reservoir's response. The stretching of u in time,
Eq. (2), belongs to the backend: the AWG plays it at 25 GS/s, the delay model
integrates it at its own step.

Backends are found by name through the entry-point group ``labrl.backends``
(declared in pyproject.toml), so a lab adds its own hardware as a plugin
without touching labrl::

    [project.entry-points."labrl.backends"]
    my-rig = "my_lab.rig:MyRigBackend"

One instance serves B >= 1 trials of one recipe in lockstep, one noise
generator per trial; ``respond_batch`` answers all of them in one call, row i
for trial i (:class:`ReservoirBackend`, "Trials").

Node-state scale, so that a recipe's ``alpha`` means the same everywhere:
``sim`` and ``awg-osc`` return the detected power as a fraction of the
modulator's peak transmission (cos^2 in [0, 1], plus noise); ``dde`` returns
x of Eq. (5).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict

from labrl.errors import BackendUnavailable, InputError

if TYPE_CHECKING:
    from labrl.recipe import Recipe

BACKEND_GROUP = "labrl.backends"


class NoSettings(BaseModel):
    """Settings of a backend that has none (``backend.<kind>: {}``)."""

    model_config = ConfigDict(extra="forbid")


class ReservoirBackend(abc.ABC):
    """Reservoirs that map masked inputs u (N,) to node states v (N,), for B >= 1 trials.

    Subclasses set ``name`` and ``Settings`` (a pydantic model for the
    recipe section ``backend.<name with - as _>``; validated with
    ``context={"reservoir": recipe.reservoir}`` so cross-checks against the
    node count or interval can raise) and implement ``respond``.

    Trials. One instance runs B trials of one recipe in lockstep (B = 1 for
    ``labrl run``, B seeds for ``labrl sweep --lockstep``), built from one
    generator per trial. Trial i is row i everywhere: ``respond_batch(U)``
    answers row i of U for trial i, drawing trial i's noise from its own
    generator only, exactly as a backend built for trial i alone would; so a
    trial's answers do not depend on the others. ``reset(trials)`` starts an
    episode of some trials, ``get_state(i)``/``set_state(state, i)`` save and
    restore trial i alone, in the form a one-trial backend uses. A backend
    that runs several trials (``max_trials`` not 1) overrides
    ``respond_batch``, ``reset``, ``get_state`` and ``set_state``; one that
    does not implements ``respond`` and inherits the rest.

    Args:
        recipe: the fully validated recipe of the run.
        settings: this backend's validated ``Settings`` instance.
        rng: the run's generator for this backend's noise, or one generator
            per trial (B = len); the backend owns them and saves each in
            ``get_state`` so a resumed trial continues the same noise sequence.

    Raises:
        InputError: more trials than ``max_trials``.
    """

    name: ClassVar[str] = ""
    Settings: ClassVar[type[BaseModel]] = NoSettings
    #: False for instruments: the same input does not give the same nodes.
    deterministic: ClassVar[bool] = True
    #: Trials one instance runs at once, None for any number. 1 (the default)
    #: for a backend with one physical reservoir, as awg-osc's instruments.
    max_trials: ClassVar[int | None] = 1
    #: The run directory, set by the run lifecycle once it exists (None outside a run);
    #: a backend may keep raw records there (awg-osc: traces/).
    run_path: Path | None = None
    #: The float32 values (ascending) every node state is one of, e.g. an ADC's levels,
    #: so the replay memory can store codes (labrl.replay); None: continuous.
    node_levels: np.ndarray | None = None

    def __init__(
        self,
        recipe: Recipe,
        settings: BaseModel,
        rng: np.random.Generator | Sequence[np.random.Generator],
    ):
        rngs = [rng] if isinstance(rng, np.random.Generator) else list(rng)
        if not rngs:
            raise ValueError(f"{self.name}: give at least one generator (one per trial)")
        if self.max_trials is not None and len(rngs) > self.max_trials:
            raise InputError(too_many_trials(self.name, self.max_trials, len(rngs)))
        self.recipe = recipe
        self.settings = settings
        #: One generator per trial; ``rng`` is trial 0's (the run's, for B = 1).
        self.rngs = rngs
        self.rng = rngs[0]
        self.n_trials: int = len(rngs)
        self.n_nodes: int = recipe.reservoir.nodes

    @classmethod
    def from_recipe(
        cls, recipe: Recipe, rng: np.random.Generator | Sequence[np.random.Generator]
    ) -> ReservoirBackend:
        """Build the backend with its settings taken from ``recipe.backend``.

        ``rng``: one generator (one trial) or a list of one per trial.
        """
        return cls(recipe, recipe.backend_settings(cls.name), rng)

    # -- lifecycle -------------------------------------------------------
    def resources(self) -> list[str]:
        """The instruments this backend drives, as VISA resource strings (none by default).

        The run lifecycle locks each one (``labrl.locks.resource_lock``) before
        :meth:`open`, so a second run on the same instrument is refused before
        anything is sent. Known from the settings alone: called before ``open``.
        """
        return []

    def open(self) -> None:  # noqa: B027 - optional hook
        """Connect or allocate. Idempotent."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources. Always safe to call, also twice; hardware outputs off."""

    def reset(self, trials: Sequence[int] | None = None) -> None:  # noqa: B027 - optional hook
        """Start of an episode of ``trials`` (indices; None: every trial). May be a no-op."""

    def __enter__(self) -> ReservoirBackend:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the reservoir ---------------------------------------------------
    @abc.abstractmethod
    def respond(self, u: np.ndarray) -> np.ndarray:
        """Node states for one input of a one-trial backend.

        Args:
            u: masked input of Eq. (1), shape ``(N,)``, float.
        Returns:
            node states v_n, shape ``(N,)``, float (float32 or float64).
        """

    def respond_batch(self, U: np.ndarray, active: Sequence[int] | None = None) -> np.ndarray:
        """Node states of every trial for its own input, ``(B, N) -> (B, N)``, a new array.

        Row i of ``U`` is trial i's input. ``active`` (indices, ascending)
        restricts the call to those trials: the other rows of ``U`` are not
        read, their answers are unspecified, and they draw no noise. The loop
        leaves out only trials that have finished (a batched reservoir may let
        them run on with zero input). The default serves a one-trial backend
        through ``respond``; backends that run several trials override it
        with one vectorised call.
        """
        U = np.asarray(U)
        if U.shape != (self.n_trials, self.n_nodes):
            raise InputError(
                f"{self.name}: inputs must have shape (B, N) = ({self.n_trials}, {self.n_nodes}),"
                f" got {U.shape}"
            )
        rows = range(self.n_trials) if active is None else active
        out = np.zeros(U.shape)
        for i in rows:
            out[i] = self.respond(U[i])
        return out

    def start_batch(self, U: np.ndarray, active: Sequence[int] | None = None) -> Any:
        """Begin :meth:`respond_batch` of ``U``; :meth:`finish_batch` of what this returns
        gives its answer: ``finish_batch(start_batch(U, a))`` is ``respond_batch(U, a)``.

        A backend whose answer takes instrument time returns once the
        instruments are working on it (waveform sent, trigger given), so the
        caller computes meanwhile (the loop runs Eq. (4) there). The default
        does all the work in :meth:`finish_batch`. Calls pair up, one pending at
        a time, and ``U`` is not changed in between (it is not copied).
        """
        return U, active

    def finish_batch(self, pending: Any) -> np.ndarray:
        """The node states ``(B, N)`` of the inputs :meth:`start_batch` began."""
        U, active = pending
        return self.respond_batch(U, active)

    # -- records and resume ----------------------------------------------
    def describe(self) -> dict[str, Any]:
        """Identity and settings, stored in the run's meta.json (``trials`` when B > 1)."""
        d = {
            "name": self.name,
            "class": f"{type(self).__module__}.{type(self).__qualname__}",
            "n_nodes": self.n_nodes,
            "deterministic": self.deterministic,
            "settings": self.settings.model_dump(mode="json"),
        }
        if self.n_trials > 1:
            d["trials"] = self.n_trials
        return d

    def get_state(self, trial: int = 0) -> dict[str, Any]:
        """Everything trial ``trial`` needs to continue bit for bit: its RNG and dynamics.

        Nested dicts and lists of numpy arrays, ints, floats, str, bool and None,
        the same for trial i of a group as for a one-trial backend of its seed.
        """
        return {"rng": self.rngs[trial].bit_generator.state}

    def set_state(self, state: dict[str, Any], trial: int = 0) -> None:
        """Restore trial ``trial`` from what ``get_state`` returned (for it or a one-trial run)."""
        self.rngs[trial].bit_generator.state = state["rng"]

    def episode_stats(self) -> dict[str, float]:
        """Per-episode figures for episodes.csv (e.g. mean step timings); reset on read.

        Read at every episode end (of any trial). The keys must be the same for
        every episode of a run.
        """
        return {}


def too_many_trials(kind: str, max_trials: int, asked: int) -> str:
    """The message for a backend asked to run more trials at once than it can."""
    runs = "one trial" if max_trials == 1 else f"{max_trials} trials"
    return (
        f"--lockstep needs a backend that runs several trials at once; {kind} runs {runs}"
        f" at a time, asked for {asked}"
    )


_registered: dict[str, type[ReservoirBackend]] = {}


def register_backend(cls: type[ReservoirBackend]) -> type[ReservoirBackend]:
    """Register a backend class by its ``name`` (for tests and in-process plugins)."""
    _registered[cls.name] = cls
    return cls


def backend_names() -> list[str]:
    """Names of every backend known, installed or registered in-process."""
    names = {ep.name for ep in entry_points(group=BACKEND_GROUP)} | set(_registered)
    return sorted(names)


def get_backend(name: str) -> type[ReservoirBackend]:
    """The backend class registered as ``name``.

    Raises:
        BackendUnavailable: no such backend, or its module fails to import.
    """
    if name in _registered:
        return _registered[name]
    for ep in entry_points(group=BACKEND_GROUP):
        if ep.name == name:
            try:
                cls = ep.load()
            except Exception as exc:  # a plugin's import error, reported by name
                raise BackendUnavailable(
                    f"backend {name!r} ({ep.value}) failed to load: {exc}"
                ) from exc
            _registered[name] = cls
            return cls
    raise BackendUnavailable(
        f"unknown backend {name!r}; installed: {', '.join(backend_names()) or 'none'}"
    )


def settings_key(kind: str) -> str:
    """Recipe section of a backend kind: ``awg-osc`` -> ``awg_osc``."""
    return kind.replace("-", "_")
