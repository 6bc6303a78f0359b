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

Node-state scale, so that a recipe's ``alpha`` means the same everywhere:
``sim`` and ``awg-osc`` return the detected power as a fraction of the
modulator's peak transmission (cos^2 in [0, 1], plus noise); ``dde`` returns
x of Eq. (5).
"""

from __future__ import annotations

import abc
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict

from labrl.errors import BackendUnavailable

if TYPE_CHECKING:
    from labrl.recipe import Recipe

BACKEND_GROUP = "labrl.backends"


class NoSettings(BaseModel):
    """Settings of a backend that has none (``backend.<kind>: {}``)."""

    model_config = ConfigDict(extra="forbid")


class ReservoirBackend(abc.ABC):
    """A reservoir that maps a masked input u (N,) to node states v (N,).

    Subclasses set ``name`` and ``Settings`` (a pydantic model for the
    recipe section ``backend.<name with - as _>``; validated with
    ``context={"reservoir": recipe.reservoir}`` so cross-checks against the
    node count or interval can raise) and implement ``respond``.

    Args:
        recipe: the fully validated recipe of the run.
        settings: this backend's validated ``Settings`` instance.
        rng: the run's generator for this backend's noise; the backend
            owns it and saves it in ``get_state`` so a resumed run
            continues the same noise sequence.
    """

    name: ClassVar[str] = ""
    Settings: ClassVar[type[BaseModel]] = NoSettings
    #: False for instruments: the same input does not give the same nodes.
    deterministic: ClassVar[bool] = True
    #: The run directory, set by the run lifecycle once it exists (None outside a run);
    #: a backend may keep raw records there (awg-osc: traces/).
    run_path: Path | None = None

    def __init__(self, recipe: Recipe, settings: BaseModel, rng: np.random.Generator):
        self.recipe = recipe
        self.settings = settings
        self.rng = rng
        self.n_nodes: int = recipe.reservoir.nodes

    @classmethod
    def from_recipe(cls, recipe: Recipe, rng: np.random.Generator) -> ReservoirBackend:
        """Build the backend with its settings taken from ``recipe.backend``."""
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

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Start of an episode (may be a no-op)."""

    def __enter__(self) -> ReservoirBackend:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the reservoir ---------------------------------------------------
    @abc.abstractmethod
    def respond(self, u: np.ndarray) -> np.ndarray:
        """Node states for one input.

        Args:
            u: masked input of Eq. (1), shape ``(N,)``, float.
        Returns:
            node states v_n, shape ``(N,)``, float (float32 or float64).
        """

    def respond_batch(self, U: np.ndarray) -> np.ndarray:
        """Node states for B independent inputs, ``(B, N) -> (B, N)``.

        The default calls ``respond`` per row; simulated backends override
        it with one vectorised call (B independent reservoirs in lockstep).
        """
        U = np.atleast_2d(U)
        return np.stack([np.asarray(self.respond(u), dtype=np.float64) for u in U])

    # -- records and resume ----------------------------------------------
    def describe(self) -> dict[str, Any]:
        """Identity and settings, stored in the run's meta.json."""
        return {
            "name": self.name,
            "class": f"{type(self).__module__}.{type(self).__qualname__}",
            "n_nodes": self.n_nodes,
            "deterministic": self.deterministic,
            "settings": self.settings.model_dump(mode="json"),
        }

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue bit for bit (picklable): RNG and dynamics."""
        return {"rng": self.rng.bit_generator.state}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what ``get_state`` returned."""
        self.rng.bit_generator.state = state["rng"]

    def episode_stats(self) -> dict[str, float]:
        """Per-episode figures for episodes.csv (e.g. mean step timings); reset on read.

        The keys must be the same for every episode of a run.
        """
        return {}

    @classmethod
    def lockstep(cls, recipe: Recipe, rngs: list[np.random.Generator]) -> LockstepReservoirs:
        """B reservoirs of one recipe, one per trial (``rngs[i]`` is trial i's backend RNG).

        Row i must give exactly what ``from_recipe(recipe, rngs[i])`` gives for the
        same inputs. The default runs B instances one after another; simulated
        backends override it with one vectorised call per step.
        """
        return LockstepReservoirs([cls(recipe, recipe.backend_settings(cls.name), g) for g in rngs])


class LockstepReservoirs:
    """B independent reservoirs advanced together (``labrl.lockstep.train_many``).

    Each global step every unfinished trial presents one input; finished
    trials are left out of ``rows``.
    """

    def __init__(self, members: list[ReservoirBackend]):
        self.members = members
        self.n_nodes = members[0].n_nodes

    def __len__(self) -> int:
        return len(self.members)

    def open(self) -> None:
        for m in self.members:
            m.open()

    def close(self) -> None:
        errors = []
        for m in self.members:  # close every member even if one fails
            try:
                m.close()
            except Exception as exc:
                errors.append(exc)
        if errors:
            raise errors[0]

    def reset_rows(self, rows: np.ndarray) -> None:
        """Episode start for trials ``rows``."""
        for i in rows:
            self.members[i].reset()

    def respond_rows(self, U: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Node states (len(rows), N) float32 for inputs U (len(rows), N) of trials ``rows``."""
        out = np.empty((len(rows), self.n_nodes), dtype=np.float32)
        for j, i in enumerate(rows):
            out[j] = self.members[i].respond(U[j])
        return out

    def member_state(self, i: int) -> dict[str, Any]:
        """Trial i's backend state in ``get_state``'s form (for ``--resume``)."""
        return self.members[i].get_state()

    def describe(self) -> dict[str, Any]:
        return self.members[0].describe()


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
