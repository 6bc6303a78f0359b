"""The resumable state file (``state/latest.npz``): nested data as one numpy archive, no pickle.

A state is nested dicts (str keys), lists and tuples of numpy arrays, numpy
scalars, Python ints of any size (``bit_generator.state`` holds 128-bit
ints), floats (nan and inf too), str, bool and None. :func:`encode` splits it
into its arrays and a JSON tree that names them; :func:`write` stores both
in one uncompressed ``.npz``, the tree as the uint8 entry ``__tree__``
(UTF-8 JSON), the arrays as ``a0``, ``a1``, ... Tree and arrays share one
file, so one rename replaces both: a reader never sees a tree of one save
with the arrays of another. :func:`read` opens it with
``np.load(..., allow_pickle=False)``: reading a state never runs code.

JSON tree nodes: null, true/false, strings, ints (all digits) and finite
floats as themselves; lists as arrays; ``{"$tuple": [...]}``;
``{"$float": "nan" | "inf" | "-inf"}``; ``{"$int": "0x..."}`` (past 1000
bits); ``{"$array": "a3"}``;
``{"$scalar": "a4"}`` (a 0-d entry read back as a numpy scalar); a dict as
an object, or ``{"$dict": {...}}`` when one of its keys starts with ``$``.
The root is ``{"format": "labrl-state", "version": 1, "tree": node}``.
"""

from __future__ import annotations

import json
import math
import zipfile
from typing import IO, Any

import numpy as np
from numpy.lib.npyio import NpzFile

FORMAT, VERSION = "labrl-state", 1
TREE_ENTRY = "__tree__"


class StateFormatError(ValueError):
    """A state that cannot be stored (an unsupported type) or a file that is not one."""


def encode(state: Any) -> tuple[bytes, dict[str, np.ndarray]]:
    """Split ``state`` into its JSON tree (UTF-8) and its arrays by entry name.

    Raises:
        StateFormatError: a value of another type, a non-str dict key, or an
            object-dtype array (it would need pickle), named by its path.
    """
    arrays: dict[str, np.ndarray] = {}

    def node(value: Any, where: str) -> Any:
        if isinstance(value, np.ndarray | np.generic):  # before float: np.float64 is a float
            arr = np.asarray(value)
            if arr.dtype.hasobject:
                raise StateFormatError(f"{where}: an object-dtype array cannot be stored")
            name = f"a{len(arrays)}"
            arrays[name] = arr
            return {"$array" if isinstance(value, np.ndarray) else "$scalar": name}
        if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 1000:
            return {"$int": hex(value)}  # past Python's 4300-digit limit of int <-> decimal str
        if value is None or isinstance(value, bool | int | str):
            return value
        if isinstance(value, float):
            return value if math.isfinite(value) else {"$float": repr(value)}
        if isinstance(value, list):
            return [node(v, f"{where}[{i}]") for i, v in enumerate(value)]
        if isinstance(value, tuple):
            return {"$tuple": [node(v, f"{where}[{i}]") for i, v in enumerate(value)]}
        if isinstance(value, dict):
            out = {}
            for k, v in value.items():
                if not isinstance(k, str):
                    raise StateFormatError(f"{where}: dict key {k!r} is not a str")
                out[k] = node(v, f"{where}[{k!r}]")
            return {"$dict": out} if any(k.startswith("$") for k in out) else out
        raise StateFormatError(f"{where}: a {type(value).__name__} cannot be stored")

    tree = {"format": FORMAT, "version": VERSION, "tree": node(state, "state")}
    return json.dumps(tree, allow_nan=False, separators=(",", ":")).encode(), arrays


def decode(tree_json: bytes, arrays: dict[str, np.ndarray]) -> Any:
    """The state that :func:`encode` split into ``tree_json`` and ``arrays``.

    Raises:
        StateFormatError: not a labrl state tree, or a name with no array.
    """
    try:
        root = json.loads(tree_json.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StateFormatError(f"its tree is not JSON ({exc})") from None
    if not isinstance(root, dict) or root.get("format") != FORMAT or "tree" not in root:
        raise StateFormatError("not a labrl state file")
    if root.get("version") != VERSION:
        raise StateFormatError(f"state format version {root.get('version')}, expected {VERSION}")

    def array(name: Any) -> np.ndarray:
        if not isinstance(name, str) or name not in arrays:
            raise StateFormatError(f"the tree names an array {name!r} the file does not hold")
        return arrays[name]

    def value(n: Any) -> Any:
        if isinstance(n, list):
            return [value(v) for v in n]
        if not isinstance(n, dict):
            return n
        if len(n) == 1:
            ((tag, inner),) = n.items()
            if tag == "$array":
                return array(inner)
            if tag == "$scalar":
                return array(inner)[()]
            if tag == "$tuple" and isinstance(inner, list):
                return tuple(value(v) for v in inner)
            if tag == "$float" and inner in ("nan", "inf", "-inf"):
                return float(inner)
            if tag == "$int" and isinstance(inner, str):
                try:
                    return int(inner, 16)
                except ValueError:
                    raise StateFormatError(f"bad $int node {inner[:40]!r}") from None
            if tag == "$dict" and isinstance(inner, dict):
                return {k: value(v) for k, v in inner.items()}
        if any(k.startswith("$") for k in n):
            raise StateFormatError(f"unknown tree node {sorted(n)}")
        return {k: value(v) for k, v in n.items()}

    return value(root["tree"])


def write(fh: IO[bytes], state: Any) -> None:
    """Write ``state`` to the open binary file ``fh`` as one .npz archive."""
    write_encoded(fh, *encode(state))


def write_encoded(fh: IO[bytes], tree_json: bytes, arrays: dict[str, np.ndarray]) -> None:
    """Write what :func:`encode` returned to ``fh`` as one .npz archive."""
    entries = {TREE_ENTRY: np.frombuffer(tree_json, np.uint8), **arrays}
    np.savez(fh, allow_pickle=False, **entries)


def read(path: Any) -> Any:
    """The state stored at ``path`` (``np.load`` with pickle off: never runs code).

    Raises:
        StateFormatError: the file is not a readable labrl state.
    """
    try:
        archive = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:  # pickle refused too
        raise StateFormatError(f"not a readable .npz archive ({exc})") from None
    if not isinstance(archive, NpzFile):
        raise StateFormatError("not a labrl state file (a single array, not an archive)")
    try:
        with archive:
            if TREE_ENTRY not in archive.files:
                raise StateFormatError("not a labrl state file (no tree)")
            tree = archive[TREE_ENTRY]
            if tree.dtype != np.uint8 or tree.ndim != 1:
                raise StateFormatError("not a labrl state file (its tree is not bytes)")
            arrays = {name: archive[name] for name in archive.files if name != TREE_ENTRY}
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise StateFormatError(f"a damaged .npz archive ({exc})") from None
    return decode(tree.tobytes(), arrays)
