"""Fuzzing recipe files and ``--set`` values: a valid recipe or one line naming a key or file.

Seeded and bounded: a few hundred mutated recipe files (type swaps, non-finite,
huge and negative numbers, deep nesting, unicode, duplicate keys, aliases,
tags, empty files, binary junk, truncation) and ``--set`` items go through
``load_recipe`` + ``check_task``. Each must give a recipe or an
:class:`~labrl.errors.InputError` whose message is one printable line starting
with the file or ``--set``; no other exception, and memory stays bounded. A
sample of the refused ones then goes through the real command line
(``labrl validate`` and ``labrl run --episodes 1`` as subprocesses).
"""

from __future__ import annotations

import random
import resource
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

from labrl.errors import InputError
from labrl.recipe import load_recipe
from labrl.recipe_file import RecipeDumper
from labrl.task import check_task
from tests.conftest import LAB_CONFIGS
from tests.test_bad_input import refusals, same_line, subprocess_cli

SEED = 20140514
N_FILES = 320
N_SETS = 240
N_CLI = 4  # inputs through the real command line (two subprocesses each)

#: Values swapped in for a leaf: wrong types, non-finite, huge, tiny, negative, unicode.
VALUES: list[Any] = [
    True, False, None, "yes", "no", "on", "", " ", "x" * 500, "1e-5", "0x10", "nan",
    0, -1, 1, 2, -(10**6), 10**30, -(10**30), 2**63, 2**64, 1.5, -0.0, 1e308, -1e308,
    1e-320, 1e-101, 1e101, float("inf"), float("-inf"), float("nan"), [], {}, [1, 2],
    [float("nan")], {"a": 1}, "ünïcødé", "😀" * 20, "\u2028", "a\nb", "\u202eevil",
    "[sweep]", "::", "- x", b"\x00\xff", {1, 2},
]  # fmt: skip

#: YAML texts for a value, spliced in as they are (tags, aliases, flow, junk).
VALUE_TEXTS = [
    ".inf", "-.inf", ".nan", ".NaN", "1e400", "-1e400", "1e-400", "yes", "'yes'", "~", "null",
    "[]", "{}", "[1, 2, 3]", "{a: 1, a: 2}", "&a [*a]", "*nowhere", "!!binary aGVsbG8=",
    "!!set {a, b}", "!!python/object/apply:os.system [ls]", "!foo bar", "!!timestamp x",
    "2024-13-45", "!!int 0x", "!!float abc", "!!str 12", "0o17", "1_000", "1:30", "0b101",
    "99999999999999999999999999", "-99999999999999999999999", "1" * 5000, "'\\u0000'",
    '"\\0"', '"\\x07"', "|\n  text", ">-", "%YAML 1.1", "---", "...", "{", "[", "]", "}",
    "'unterminated", "\t", "? [a]\n: b", "<<: *x", "@x", "`x`", "\x00", "\ufeffx",
]  # fmt: skip


#: Values no recipe key accepts (not finite, out of range, beyond 64 bits).
NEVER_VALUES = [float("inf"), float("-inf"), float("nan"), 1e308, -1e308, 1e-320, 1e-101, 1e101,
                2**63, 2**64, 10**30, -(10**30), [float("nan")]]  # fmt: skip
#: Value texts no recipe accepts: non-finite, recursive or duplicate, unsafe tags, malformed.
NEVER_TEXTS = {".inf", "-.inf", ".nan", ".NaN", "1e400", "-1e400", "&a [*a]", "{a: 1, a: 2}",
               "!!python/object/apply:os.system [ls]", "!foo bar", "*nowhere", "{", "[",
               "99999999999999999999999999", "-99999999999999999999999", "1" * 5000,
               "'unterminated"}  # fmt: skip
#: Keys of --set items that name nothing a recipe has.
BAD_KEYS = ["agent.", ".alpha", "agent..alpha", "", "nope.x", "name.x", "agent.ALPHA", "ünï.x",
            "a" * 300, ".".join(["a"] * 40), "env.kwargs.x.y.z", "backend.awg_osc.x"]  # fmt: skip


@dataclass
class Input:
    """One fuzz input: a recipe file's bytes (or None: the packaged default), --set items,
    and whether the mutation makes it bad whatever else it holds."""

    label: str
    content: bytes | None
    items: list[str]
    must_refuse: bool = False


def base_texts() -> list[str]:
    return [p.read_text() for p in sorted(LAB_CONFIGS.glob("*.yaml"))]


def leaf_paths(data: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(data, dict) and data:
        return [p for k, v in data.items() for p in leaf_paths(v, (*path, k))]
    return [path] if path else []


def get_at(data: dict, path: tuple) -> Any:
    for k in path:
        data = data[k]
    return data


def kind_of(value: Any) -> str:
    """boolean, number or text: a key meant for one refuses the other two."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    return "text" if isinstance(value, str) else type(value).__name__


def set_at(data: dict, path: tuple, value: Any) -> None:
    for k in path[:-1]:
        data = data[k]
    data[path[-1]] = value


def dump(data: Any, rng: random.Random) -> str:
    # RecipeDumper quotes text that recipes read as a number ('1e-5'): a swapped-in text stays text
    return yaml.dump(data, Dumper=RecipeDumper, sort_keys=False, allow_unicode=rng.random() < 0.5)


def nested_text(rng: random.Random, depth: int) -> str:
    if rng.random() < 0.5:
        return "[" * depth + "1" + "]" * depth
    return "{a: " * depth + "1" + "}" * depth


def alias_bomb_text(rng: random.Random) -> str:
    levels, width = rng.randint(2, 12), rng.randint(2, 12)
    lines = ["l0: &l0 [lol]"] + [
        f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]" for i in range(1, levels)
    ]
    return "env:\n  kwargs:\n" + "".join(f"    {ln}\n" for ln in lines)


def mutate_file(rng: random.Random, text: str) -> tuple[str, bytes, bool]:
    """One mutated recipe file from a valid one: (what was done, bytes, must be refused)."""
    data = yaml.safe_load(text)
    paths = leaf_paths(data)
    kind = rng.choice(
        ["swap", "swap", "swap", "splice", "splice", "deep", "dup", "alias", "unicode", "key",
         "empty", "junk", "truncate", "flip", "multi", "valid-alias", "bom"]
    )  # fmt: skip
    if kind == "swap":
        path = rng.choice(paths)
        was = get_at(data, path)
        value = rng.choice(VALUES + NEVER_VALUES)
        set_at(data, path, value)
        must = (
            any(value is v for v in NEVER_VALUES)
            or kind_of(was) != kind_of(value)
            and ({kind_of(was), kind_of(value)} <= {"boolean", "number", "text"})
        )
        return f"swap {'.'.join(map(str, path))}", dump(data, rng).encode(), must
    if kind in {"splice", "deep"}:
        path = rng.choice(paths)
        set_at(data, path, "__SPLICE__")
        depth = rng.choice([2, 10, 30, 33, 100, 1000, 5000])
        value = rng.choice(VALUE_TEXTS) if kind == "splice" else nested_text(rng, depth)
        out = dump(data, rng).replace("__SPLICE__", value.replace("\n", "\n  "))
        must = value in NEVER_TEXTS if kind == "splice" else depth > 32
        return f"{kind} {'.'.join(map(str, path))}", out.encode(), must
    lines = text.splitlines(keepends=True)
    if kind == "dup":
        keyed = [i for i, ln in enumerate(lines) if ":" in ln and not ln.lstrip().startswith("#")]
        i = rng.choice(keyed)
        lines.insert(i + 1, lines[i] if lines[i].endswith("\n") else lines[i] + "\n")
        return f"dup line {i + 1}", "".join(lines).encode(), True
    if kind == "alias":
        if rng.random() < 0.3:
            return "recursive alias", b"env:\n  kwargs:\n    a: &a {b: *a}\n", True
        return "alias bomb", (text + "\n" + alias_bomb_text(rng)).encode(), True
    if kind == "valid-alias":
        return "valid alias", b"reservoir: {input_bias: &b 0.5}\nagent: {epsilon_min: *b}\n", False
    if kind == "unicode":
        i = rng.randrange(len(lines))
        junk = "".join(
            rng.choice("é😀\u2028\u202e\u200b\u0301\ufffd\x85\x1b[31m") for _ in range(4)
        )
        at = rng.randrange(len(lines[i]) + 1)
        lines[i] = lines[i][:at] + junk + lines[i][at:]
        return f"unicode line {i + 1}", "".join(lines).encode(), False
    if kind == "key":
        section = rng.choice([p[:-1] for p in paths if len(p) > 1] or [()])
        node = data
        for k in section:
            node = node[k]
        node[rng.choice(["colour", "ALPHA", "ünï", "", "a.b", "1", "__proto__"])] = 1
        return f"unknown key in {'.'.join(section)}", dump(data, rng).encode(), True
    if kind == "empty":
        empty = [b"", b"  \n", b"# only a comment\n", b"---\n", b"...\n", b"~\n"]
        return "empty", rng.choice(empty), False
    if kind == "junk":
        return "binary junk", bytes(rng.randrange(256) for _ in range(rng.randint(1, 2000))), False
    if kind == "truncate":
        raw = text.encode()
        return "truncated", raw[: rng.randrange(len(raw))], False
    if kind == "flip":
        raw = bytearray(text.encode())
        for _ in range(rng.randint(1, 8)):
            raw[rng.randrange(len(raw))] = rng.randrange(256)
        return "byte flips", bytes(raw), False
    if kind == "multi":
        return "two documents", (text + "\n---\n" + text).encode(), True
    return "bom", b"\xef\xbb\xbf" + text.encode(), False


def mutate_set(rng: random.Random, keys: list[str]) -> tuple[list[str], bool]:
    """One to three --set items (known, unknown or malformed keys, junk values) and whether
    one of them is bad whatever the rest holds."""
    items, must = [], False
    for _ in range(rng.randint(1, 3)):
        bad_key = rng.random() < 0.2
        key = rng.choice(BAD_KEYS if bad_key else keys)
        value = rng.choice(VALUE_TEXTS) if rng.random() < 0.6 else repr(rng.choice(VALUES))
        no_equals = rng.random() < 0.03
        items.append(key if no_equals else f"{key}={value}")
        must = must or bad_key or no_equals or value in NEVER_TEXTS
    return items, must


def known_keys() -> list[str]:
    data = load_recipe(None).to_dict()
    keys = [".".join(p) for p in leaf_paths(data)]
    extra = ["env.kwargs.max_episode_steps", "env.kwargs.render_mode", "backend.dde",
             "backend.sim", "env.obs_low", "backend.dde.lowpass_hz", "env.kwargs"]  # fmt: skip
    return keys + extra


def outcome(item: Input, path: Path | None) -> str | None:
    """None for a valid recipe, else the refusal's message; AssertionError if it is neither
    a recipe nor one line naming the file or ``--set``, or took over 10 s."""
    t0 = time.monotonic()
    try:
        check_task(load_recipe(path, item.items))
    except InputError as exc:
        msg = str(exc)
        assert "\n" not in msg and "\r" not in msg and msg.isprintable(), (item.label, msg)
        named = str(path) if path is not None else "<default recipe>"
        assert msg.startswith((named + ": ", "--set")), (item.label, msg)
        return msg
    finally:
        assert time.monotonic() - t0 < 10, f"{item.label}: took {time.monotonic() - t0:.1f} s"
    assert not item.must_refuse, f"{item.label}: accepted"
    return None


def build_inputs() -> list[Input]:
    rng = random.Random(SEED)
    texts = base_texts()
    keys = known_keys()
    inputs = []
    for _ in range(N_FILES):
        label, content, must = mutate_file(rng, rng.choice(texts))
        inputs.append(Input(label, content, [], must))
    for _ in range(N_SETS):
        items, must = mutate_set(rng, keys)
        content = None if rng.random() < 0.7 else rng.choice(texts).encode()
        inputs.append(Input(f"--set {items!r}", content, items, must))
    return inputs


@pytest.fixture(scope="module")
def fuzz_results(tmp_path_factory) -> list[tuple[Input, Path | None, str | None]]:
    """Every input's outcome, in process; raises at the first input handled badly."""
    work = tmp_path_factory.mktemp("fuzz")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    results = []
    for i, item in enumerate(build_inputs()):
        path = None
        if item.content is not None:
            path = work / f"r{i}.yaml"
            path.write_bytes(item.content)
        try:
            results.append((item, path, outcome(item, path)))
        except AssertionError:
            raise
        except Exception as exc:
            pytest.fail(f"{item.label}: {type(exc).__name__}: {exc}"[:500])
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grown_kib < 1024 * 1024, f"peak memory grew by {grown_kib} KiB"
    return results


def test_every_fuzz_input_is_a_recipe_or_one_line(fuzz_results):
    refused = [r for r in fuzz_results if r[2] is not None]
    assert len(fuzz_results) == N_FILES + N_SETS
    # The mutations are mostly bad input; a fuzz that refused nothing would test nothing.
    assert len(refused) > 0.7 * len(fuzz_results)
    assert len(refused) < len(fuzz_results)  # and some stay valid recipes


def test_a_sample_through_the_real_command_line(fuzz_results, tmp_path):
    """validate and run --episodes 1: exit 2, one line (the in-process one), --out empty."""
    rng = random.Random(SEED + 1)
    candidates = []
    for item, path, msg in fuzz_results:
        if msg is None or path is None:
            continue
        # run adds --set run.episodes=1: keep inputs it refuses for the same reason
        try:
            check_task(load_recipe(path, [*item.items, "run.episodes=1"]))
        except InputError as exc:
            if same_line(str(exc)) == same_line(msg):
                candidates.append((item, path, msg))
    sample = rng.sample(candidates, N_CLI)

    def check(job: tuple[int, tuple[Input, Path, str]]) -> list[str]:
        i, (item, path, msg) = job
        problems, lines = refusals(subprocess_cli, path, item.items, tmp_path / f"out{i}")
        if lines["validate"] != same_line(f"labrl: error: {msg}"):
            problems.append(f"the command line says {lines['validate']!r}, not {msg!r}")
        return [f"{item.label}: {p}" for p in problems]

    with ThreadPoolExecutor(max_workers=2) as pool:
        problems = [p for ps in pool.map(check, enumerate(sample)) for p in ps]
    assert not problems, problems
