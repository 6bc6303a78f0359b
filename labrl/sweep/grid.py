"""The sweep grid: ``--grid KEY=V1,V2,...`` axes, ``start:stop:step`` ranges, ``--seeds``.

Values stay YAML texts (what ``--set`` receives), one canonical text per
number, so ``0.0004`` and ``4e-4`` are one value. The size of the product is
known before it is expanded, and a sweep above :data:`MAX_TRIALS` trials is
refused before anything is allocated.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from decimal import Decimal, DecimalException
from typing import Any

import yaml

from labrl.errors import InputError

#: Most trials one sweep may hold (grid points x seeds); also the most values of one axis.
MAX_TRIALS = 100_000
#: ``start:stop:step``, three decimal numbers (``0:1.2:0.1``, ``1e-5:5e-5:1e-5``).
_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_RANGE = re.compile(rf"^\s*({_NUMBER})\s*:\s*({_NUMBER})\s*:\s*({_NUMBER})\s*$")


@dataclass(frozen=True)
class Axis:
    """One ``--grid`` key and its values, as YAML texts (what ``--set`` receives)."""

    key: str
    texts: tuple[str, ...]

    @property
    def values(self) -> list[Any]:
        """The values as YAML reads them (numbers, booleans, strings)."""
        return [yaml.safe_load(t) for t in self.texts]


def _range_parts(text: str) -> tuple[Decimal, Decimal, Decimal, int, bool] | None:
    """(start, stop, step, number of values, integral) of a ``start:stop:step`` text.

    Raises:
        InputError: a zero step, a step that points away from stop, over MAX_TRIALS values.
    """
    m = _RANGE.match(text)
    if m is None:
        return None
    start, stop, step = (_decimal(g, f"range {text!r}") for g in m.groups())
    if step == 0:
        raise InputError(f"range {text!r}: step must not be 0")
    try:
        if (stop - start) * step < 0:
            raise InputError(f"range {text!r}: the step points away from stop")
        intervals = (stop - start) / step
    except DecimalException:
        raise InputError(f"range {text!r}: the numbers are out of range") from None
    if intervals >= MAX_TRIALS:  # compared as a decimal: 1e999 has no int to print
        raise InputError(f"range {text!r}: over the limit of {MAX_TRIALS:,} values")
    n = int(intervals) + 1
    integral = not any(c in g for g in m.groups() for c in ".eE")
    return start, stop, step, n, integral


def expand_range(text: str) -> list[str] | None:
    """``start:stop:step`` -> the values from start to stop inclusive, as decimal texts.

    Decimal arithmetic keeps ``0:1.2:0.1`` at exactly 13 values (0.0 ... 1.2)
    with no 0.30000000000000004; ``None`` when ``text`` is not a range.

    Raises:
        InputError: a zero step, a step that points away from stop, over MAX_TRIALS values.
    """
    parts = _range_parts(text)
    if parts is None:
        return None
    start, _, step, n, integral = parts
    # Fixed-point texts: YAML 1.1 reads "1e-05" as a string, "0.00001" as a float.
    return [
        format(start + i * step, "f") if integral else _float_text(start + i * step)
        for i in range(n)
    ]


def _decimal(number: str, where: str) -> Decimal:
    """A number text as a Decimal, refused outside float's range (YAML could not read it)."""
    d = Decimal(number)
    if d != 0 and not -300 <= d.adjusted() <= 300:
        raise InputError(f"{where}: {number} is out of range (|exponent| over 300)")
    return d


def _count(piece: str) -> int:
    """How many values a ``--grid`` piece stands for (a range's length, else 1)."""
    parts = _range_parts(piece)
    return 1 if parts is None else parts[3]


def _float_text(v: Decimal) -> str:
    """A decimal as a fixed-point text YAML reads as a float (``0.1``, ``2.0``)."""
    s = format(v.normalize(), "f") if v != 0 else "0"
    return s if "." in s else s + ".0"


def grid_value_key(text: str) -> str:
    """A grid value's identity: ``0``, ``0.0`` and ``0.00`` are one value, ``sim`` another."""
    try:
        value = yaml.safe_load(text)
    except (yaml.YAMLError, ValueError):  # a hand-edited trials.csv: compare the text itself
        return repr(text)
    if isinstance(value, int | float) and not isinstance(value, bool):
        try:
            return repr(float(value))
        except OverflowError:  # an int past float's range is its own value
            return repr(value)
    return repr(value)


def split_values(text: str) -> list[str]:
    """``text`` split at the commas outside brackets and quotes: ``[0,1],[2,3]`` is two values."""
    pieces, depth, quote, start = [], 0, "", 0
    for i, c in enumerate(text):
        if quote:
            quote = "" if c == quote else quote
        elif c in "'\"":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth = max(0, depth - 1)
        elif c == "," and depth == 0:
            pieces.append(text[start:i])
            start = i + 1
    pieces.append(text[start:])
    return pieces


def _split_item(item: str) -> tuple[str, list[str]]:
    """``KEY=V1,V2,...`` -> (key, value pieces), the key and pieces checked."""
    if "=" not in item:
        raise InputError(f"--grid {item!r}: expected KEY=V1,V2,... or KEY=start:stop:step")
    key, _, rest = item.partition("=")
    key = key.strip()
    if not key or any(not part.strip() for part in key.split(".")) or " " in key:
        raise InputError(
            f"--grid {item!r}: expected a dotted recipe key, e.g. reservoir.input_bias"
        )
    if key == "run.seed":
        raise InputError("--grid run.seed: the seeds are the trials; use --trials N or --seeds")
    pieces = [piece.strip() for piece in split_values(rest)]
    if any(not piece for piece in pieces):
        raise InputError(f"--grid {key}: empty value in {rest!r}")
    return key, pieces


def axis_length(item: str) -> tuple[str, int]:
    """(key, number of values) of a ``--grid`` item, counted without listing the values.

    Raises:
        InputError: as :func:`parse_grid`, for the key and the ranges.
    """
    key, pieces = _split_item(item)
    return key, sum(_count(piece) for piece in pieces)


def parse_grid(item: str) -> Axis:
    """``KEY=V1,V2,...`` (each ``Vi`` a YAML value or a ``start:stop:step`` range) -> Axis.

    A value may hold commas inside brackets or quotes (``env.obs_low=[0,0],[1,1]``).

    Raises:
        InputError: no ``=``, a malformed key, no values, a repeated value, over
            MAX_TRIALS values.
    """
    key, pieces = _split_item(item)
    n_values = sum(_count(piece) for piece in pieces)
    if n_values > MAX_TRIALS:  # refused before a list of its values exists
        raise InputError(
            f"--grid {key}: {n_values:,} values, over the limit of {MAX_TRIALS:,} trials"
        )
    texts: list[str] = []
    for piece in pieces:
        expanded = expand_range(piece)
        if expanded is None and re.fullmatch(_NUMBER, piece):
            # One canonical text per number: "4e-4" (a string to YAML 1.1) -> "0.0004".
            integral = not any(c in piece for c in ".eE")
            d = _decimal(piece, f"--grid {key}")
            texts.append(format(d, "f") if integral else _float_text(d))
        elif expanded is None:
            try:
                yaml.safe_load(piece)
            except (yaml.YAMLError, ValueError, OverflowError) as exc:
                problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
                raise InputError(
                    f"--grid {key}: value {piece!r} is not valid YAML: {problem}"
                ) from None
            texts.append(piece)
        else:
            texts.extend(expanded)
    seen: set[str] = set()
    for t in texts:
        canon = grid_value_key(t)
        if canon in seen:
            raise InputError(f"--grid {key}: value {t} is given twice")
        seen.add(canon)
    return Axis(key, tuple(texts))


def parse_seeds(text: str) -> list[int]:
    """``--seeds 0,1,2`` or ``0:9:1`` -> a list of distinct seeds >= 0."""
    axis = parse_grid(f"seeds={text}")
    seeds = axis.values
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise InputError(f"--seeds {text!r}: seeds are integers >= 0")
    return seeds


def check_size(lengths: Sequence[tuple[str, int]], n_seeds: int) -> int:
    """The number of trials, the product of the axis lengths x seeds, from the lengths
    (:func:`axis_length`): a sweep is refused before its grid is expanded.

    Raises:
        InputError: over :data:`MAX_TRIALS`, naming each axis and its length.
    """
    n = math.prod(length for _, length in lengths) * n_seeds
    if n > MAX_TRIALS:
        sizes = "".join(f"{key} ({length:,} values) x " for key, length in lengths)
        raise InputError(
            f"{'--grid' if lengths else '--trials'}: {sizes}{n_seeds:,} seeds = {n:,} trials, "
            f"over the limit of {MAX_TRIALS:,}; sweep fewer values or seeds"
        )
    return n


def expand(axes: Sequence[Axis]) -> list[dict[str, str]]:
    """The grid points: the product of the axes, first axis slowest; ``[{}]`` for no axes."""
    return [
        dict(zip([a.key for a in axes], combo, strict=True))
        for combo in itertools.product(*(a.texts for a in axes))
    ]


__all__ = [
    "MAX_TRIALS",
    "Axis",
    "axis_length",
    "check_size",
    "expand",
    "expand_range",
    "grid_value_key",
    "parse_grid",
    "parse_seeds",
    "split_values",
]
