"""The readout's view of the node states: the paper's raw v, or v centred (and scaled).

``agent.readout`` chooses what Eq. (3)-(4) see:

- ``paper``: x = v, Q(s, a) = w_a . v (Eq. (3) as published);
- ``centered``: x = (v - c, 1), Q(s, a) = w_a . (v - c) + w_a0;
- ``standardized``: x = ((v - c) / sigma, 1), per-node scaling on top.

c (and sigma) are the mean (and standard deviation) of each node over
``agent.readout_probes`` responses of the run's own reservoir to uniform
random inputs in the encoder's range (normalised states s in [-1, 1]^N_s,
u = (mu s, b) M, Eq. (1)), measured once when the run starts. The mean is
what dominates the node states' first singular value (most nodes sit near
their operating point on cos^2); without it Eq. (4)'s step along the other
directions is orders of magnitude slower (REPRODUCTION.md, MountainCar).

The probe leaves the reservoir as it found it on a simulated backend: each
trial's backend state (its noise generator, the delay line) is saved before
and restored after, so a centred run sees the same node states as a run of
the paper's readout with that seed. The measured c is written to the run
directory (``readout.npz``) and into the resumable state; a resumed run and
a frozen-weight evaluation read it back and never measure again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labrl.backend import ReservoirBackend
from labrl.errors import InputError
from labrl.features import NodeFeatures
from labrl.recipe import Recipe
from labrl.runs import atomic_write

READOUT_FILE = "readout.npz"
READOUTS = ("paper", "centered", "standardized")
#: SeedSequence stream of the probe inputs (labrl.loop.Seeds uses 0-4).
PROBE_STREAM = 5


@dataclass(frozen=True)
class NodeCenter:
    """What the readout subtracts and multiplies: x_i = (v_i - center_i) * scale_i, x_N = 1.

    Attributes:
        readout: ``centered`` or ``standardized``.
        center: (N,) float64, c, node units (as the backend returns them).
        scale: (N,) float64, 1 / beta for ``centered``, 1 / (beta sigma_i) for
            ``standardized``.
        spread: (N,) float64, sigma_i of the probe responses (recorded either way).
        probes: number of probe responses behind c.
        bias_value: beta (``agent.readout_bias``; ``norm``: ||c||): the node features are
            divided by it, so next to them the constant 1 is beta times what it is in
            x = ((v - c) s, 1).
    """

    readout: str
    center: np.ndarray
    scale: np.ndarray
    spread: np.ndarray
    probes: int
    bias_value: float = 1.0

    @property
    def n_features(self) -> int:
        """Length of x: N node states and the constant 1."""
        return self.center.size + 1

    def features(self) -> NodeFeatures:
        """The feature map the readout and the compiled Eq. (4) apply: x = ((v - c) * s, 1)."""
        return NodeFeatures(center=self.center, scale=self.scale, bias=True)

    def transform(self, v: np.ndarray) -> np.ndarray:
        """x for node states (..., N) -> (..., N + 1), float32, as :meth:`features` computes."""
        f = self.features()
        v = np.asarray(v, dtype=np.float32)
        return np.stack([f.transform(row) for row in v.reshape(-1, v.shape[-1])]).reshape(
            *v.shape[:-1], v.shape[-1] + 1
        )

    def state(self) -> dict[str, object]:
        """For the resumable state and ``readout.npz``."""
        return {
            "readout": self.readout,
            "center": self.center,
            "scale": self.scale,
            "spread": self.spread,
            "probes": self.probes,
            "bias_value": self.bias_value,
        }

    @classmethod
    def from_state(cls, state: dict, where: str) -> NodeCenter:
        """Rebuild from :meth:`state`; InputError naming ``where`` if it is not one."""
        try:
            readout = str(state["readout"])
            center = np.asarray(state["center"], dtype=np.float64)
            scale = np.asarray(state["scale"], dtype=np.float64)
            spread = np.asarray(state["spread"], dtype=np.float64)
            probes = int(state["probes"])
            bias_value = float(state.get("bias_value", 1.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: not a readout centre ({exc})") from None
        ok = center.ndim == 1 and scale.shape == center.shape == spread.shape
        if readout not in READOUTS[1:] or not ok or not np.all(np.isfinite(center)):
            raise InputError(f"{where}: not a readout centre (readout {readout!r}, shapes)")
        return cls(readout, center, scale, spread, probes, bias_value)


def probe_inputs(
    mask: np.ndarray, input_scale: float, input_bias: float, rng: np.random.Generator, n: int
) -> np.ndarray:
    """``n`` masked inputs u = (mu s, b) M, Eq. (1), of uniform random states s in [-1, 1]^N_s.

    Args:
        mask: (N_s + 1, N) input mask M of the run.
        input_scale, input_bias: mu and b.
    Returns:
        (n, N) float64.
    """
    n_state = mask.shape[0] - 1
    s = rng.uniform(-1.0, 1.0, size=(n, n_state))
    return input_scale * (s @ mask[:n_state]) + input_bias * mask[n_state]


def measure_centers(
    backend: ReservoirBackend,
    inputs: list[np.ndarray],
    readout: str,
    bias: float | str = 1.0,
) -> list[NodeCenter]:
    """c (and sigma) of every trial of ``backend`` from its responses to its own ``inputs[i]``.

    Trial i answers ``inputs[i]`` (P, N) row by row, one ``respond_batch``
    call per probe for all trials at once (P round trips on an instrument,
    whatever the number of trials). Each trial's backend state is restored
    afterwards, so the probe changes nothing that follows on a simulated
    backend. ``bias`` is beta (``agent.readout_bias``): a number, or ``norm``
    for ||c||; the node features are divided by it.

    Raises:
        InputError: ``readout`` is not ``centered`` or ``standardized``.
    """
    if readout not in READOUTS[1:]:
        raise InputError(f"agent.readout: {readout!r} has no centre to measure")
    n_trials, n_nodes = backend.n_trials, backend.n_nodes
    n_probe = inputs[0].shape[0]
    saved = [backend.get_state(i) for i in range(n_trials)]
    U = np.zeros((n_trials, n_nodes))
    R = np.zeros((n_probe, n_trials, n_nodes))
    for k in range(n_probe):
        for i in range(n_trials):
            U[i] = inputs[i][k]
        R[k] = np.asarray(backend.respond_batch(U), dtype=np.float64)
    for i, st in enumerate(saved):
        backend.set_state(st, i)
    out = []
    for i in range(n_trials):
        center, spread = R[:, i].mean(axis=0), R[:, i].std(axis=0)
        if readout == "standardized":
            # a node that does not move has nothing to scale: leave it as centred
            scale = np.where(spread > 1e-9, 1.0 / np.maximum(spread, 1e-9), 1.0)
        else:
            scale = np.ones(n_nodes)
        beta = float(np.linalg.norm(center)) if bias == "norm" else float(bias)
        out.append(NodeCenter(readout, center, scale / beta, spread, n_probe, beta))
    return out


def probe_report(
    backend: ReservoirBackend, recipe: Recipe, per_call: int | None = None
) -> tuple[str, bool]:
    """One line on the recipe's readout centre, measured through ``backend`` (open), and
    whether the nodes move: ``readout_probes`` probes, ``per_call`` (default
    ``backend.n_trials``) rows per ``respond_batch`` (one round trip on an
    instrument), the recipe's mask, mu and b.

    For ``labrl doctor`` and ``labrl calibrate``: the bench's c, not any run's.
    """
    from labrl.task import make_env
    from labrl.trial import Seeds, make_encoder  # labrl.trial imports this module

    env = make_env(recipe)
    try:
        mask = make_encoder(recipe, env).mask
    finally:
        env.close()
    n, res, B = recipe.agent.readout_probes, recipe.reservoir, per_call or backend.n_trials
    U = probe_inputs(mask, res.input_scale, res.input_bias, Seeds(recipe.run.seed).probes(), n)
    trips = -(-n // B)
    padded = np.zeros((trips * B, backend.n_nodes))
    padded[:n] = U
    R = np.concatenate(
        [np.asarray(backend.respond_batch(padded[k * B : (k + 1) * B])) for k in range(trips)]
    )[:n]
    center, spread = R.mean(axis=0), R.std(axis=0)
    ok = bool(np.all(np.isfinite(center)) and spread.mean() > 0)
    line = (
        f"{n} probes in {trips} round trips: c {center.mean():.4f} mean over nodes, "
        f"{center.min():.4f} .. {center.max():.4f}; spread {spread.mean():.4f} mean"
    )
    return line, ok


def save_center(run_path: Path, center: NodeCenter) -> None:
    """Write ``readout.npz`` into the run directory (atomically, no pickle)."""
    st = center.state()
    arrays = {k: np.asarray(v) for k, v in st.items()}
    atomic_write(Path(run_path) / READOUT_FILE, lambda fh: np.savez(fh, **arrays))


def load_center(run_path: Path) -> NodeCenter | None:
    """The run's measured centre, or None if it has none (a run of the paper's readout)."""
    path = Path(run_path) / READOUT_FILE
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            st = {k: data[k] for k in data.files}
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path}: not a readable readout centre ({exc})") from None
    st = {k: (v.item() if v.ndim == 0 else v) for k, v in st.items()}
    return NodeCenter.from_state(st, str(path))
