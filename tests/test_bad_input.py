"""Bad input refused before anything is made (issue 14, item 5): one table, every item.

Each case is a recipe file and ``--set`` items that must be refused with one
line naming the file (or ``--set KEY``) and the dotted key. In process
(``load_recipe`` + ``check_task``), then through the real command line:
``labrl validate`` and ``labrl run --episodes 1`` exit 2 with that one line on
stderr, no traceback, the same line for both, and ``--out`` left empty.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

from labrl.errors import InputError
from labrl.recipe import load_recipe
from labrl.recipe_file import MAX_DEPTH, MAX_RECIPE_BYTES
from labrl.task import check_task


@dataclass
class Case:
    """``make(tmp)`` writes what the case needs and returns (recipe file or None, --set items)."""

    id: str
    make: Callable[[Path], tuple[Path | None, list[str]]]
    names: str  # the dotted key the message names ("" when the file as a whole is refused)
    says: str  # words of what was expected


def sets(*items: str) -> Callable[[Path], tuple[None, list[str]]]:
    return lambda tmp: (None, list(items))


def text(body: str | bytes, name: str = "recipe.yaml") -> Callable[[Path], tuple[Path, list]]:
    def make(tmp: Path) -> tuple[Path, list]:
        p = tmp / name
        p.write_bytes(body if isinstance(body, bytes) else body.encode())
        return p, []

    return make


def fifo(tmp: Path) -> tuple[Path, list]:
    p = tmp / "recipe.fifo"
    os.mkfifo(p)
    return p, []


def directory(tmp: Path) -> tuple[Path, list]:
    p = tmp / "recipe.d"
    p.mkdir()
    return p, []


def alias_bomb(levels: int = 9, width: int = 9) -> str:
    """The billion-laughs shape: each anchor a list of ``width`` aliases of the previous one."""
    lines = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]")
    return "env:\n  kwargs:\n" + "".join(f"    {ln}\n" for ln in lines)


CASES = [
    # -- the issue's list -------------------------------------------------------------
    Case("nesting-5000", text("env:\n  kwargs:\n    a: " + "[" * 5000 + "]" * 5000 + "\n"),
         "", f"nesting deeper than {MAX_DEPTH} levels"),
    Case("set-nesting-5000", sets("env.kwargs.a=" + "[" * 5000 + "]" * 5000),
         "env.kwargs.a", "nesting deeper"),
    Case("bandwidth-inf", sets("backend.sim.detector_bandwidth_hz=.inf"),
         "backend.sim.detector_bandwidth_hz", "finite"),
    Case("max-episode-steps-0", sets("env.kwargs={max_episode_steps: 0}"),
         "env.kwargs.max_episode_steps", ">= 1"),
    Case("alias-bomb", text(alias_bomb()), "", "aliases are expanded"),
    Case("fifo", fifo, "", "a FIFO"),
    Case("weight-init-inf", sets("agent.weight_init=.inf"), "agent.weight_init", "finite"),
    Case("render-mode-human", text("env:\n  kwargs: {render_mode: human}\n"),
         "env.kwargs.render_mode", "renders nothing"),
    Case("three-bounds-cartpole", sets("env.obs_low=[-1, -1, -1]", "env.obs_high=[1, 1, 1]"),
         "env.obs_low", "4 observation elements, the recipe gives 3"),
    Case("nodes-true", sets("reservoir.nodes=true"), "reservoir.nodes", "valid integer"),
    Case("input-bias-yes", sets("reservoir.input_bias=yes"), "reservoir.input_bias",
         "valid number"),
    Case("backend-sim-list", sets("backend.sim=[]"), "backend.sim", "dictionary"),
    Case("duplicate-section", text("agent: {alpha: 1.0e-4}\nagent: {gamma: 0.9}\n"),
         "agent", "duplicate key (lines 1 and 2)"),
    Case("duplicate-nested", text("backend:\n  sim:\n    noise_std: 0.0\n    noise_std: 0.1\n"),
         "backend.sim.noise_std", "duplicate key"),
    Case("epsilon-decay-inf", sets("agent.epsilon_decay=.inf"), "agent.epsilon_decay", "finite"),
    Case("adc-low-nan", sets("backend.sim.adc_low=.nan"), "backend.sim.adc_low", "finite"),
    Case("adc-high-inf", text("backend:\n  sim: {adc_high: .inf}\n"), "backend.sim.adc_high",
         "finite"),
    Case("memory-over-machine", sets("agent.memory=10000000", "reservoir.nodes=100000"),
         "agent.memory", "GiB"),
    # -- the brief's list --------------------------------------------------------------
    Case("bool-string-yes", sets("agent.bootstrap_truncated='yes'"),
         "agent.bootstrap_truncated", "valid boolean"),
    Case("number-as-string", text("run: {seed: '3'}\n"), "run.seed", "valid integer"),
    Case("bool-as-float", sets("agent.alpha=false"), "agent.alpha", "valid number"),
    Case("other-backend-nan", sets("backend.dde.lowpass_hz=.nan"), "backend.dde.lowpass_hz",
         "finite"),
    Case("huge-float", sets("backend.sim.detector_bandwidth_hz=1e308"),
         "backend.sim.detector_bandwidth_hz", "out of range"),
    Case("huge-int", sets("run.seed=99999999999999999999999"), "run.seed", "64 bits"),
    Case("kwargs-inf", sets("env.kwargs.sutton_barto_reward=-.inf"),
         "env.kwargs.sutton_barto_reward", "finite"),
    Case("recursive-alias", text("env:\n  kwargs:\n    a: &a [1, *a]\n"), "", "contains it"),
    Case("set-duplicate-key", sets("env.kwargs={a: 1, a: 2}"), "env.kwargs.a", "duplicate"),
    Case("over-size", text("# padding\n" * (MAX_RECIPE_BYTES // 10 + 1)), "", "1 MiB"),
    Case("directory", directory, "", "a directory"),
    Case("device", lambda tmp: (Path("/dev/null"), []), "", "a device"),
    Case("unreadable", lambda tmp: (Path("/proc/self/mem"), []), "", "cannot read recipe"),
    Case("missing", lambda tmp: (tmp / "nope.yaml", []), "", "not found"),
    Case("binary-junk", text(b"\x00\x9f\x92\x96junk\x07"), "", ""),
    Case("not-a-mapping", text("- a\n- b\n"), "", "mapping"),
    Case("kwargs-unknown", sets("env.kwargs.colour=red"), "env.kwargs.colour",
         "takes no such argument"),
    Case("kwargs-wrong-type", sets("env.kwargs.sutton_barto_reward='yes'"),
         "env.kwargs.sutton_barto_reward", "a boolean"),
    Case("kwargs-not-mapping", sets("env.kwargs=[1, 2]"), "env.kwargs", "dictionary"),
    Case("bounds-not-finite", text("env: {obs_low: [0, 0, 0, .nan], obs_high: [1, 1, 1, 1]}\n"),
         "env.obs_low.3", "finite"),
    Case("bounds-low-above-high", sets("env.obs_low=[0, 0, 0, 2]", "env.obs_high=[1, 1, 1, 1]"),
         "env.obs_high", "high > low"),
    Case("unknown-task", sets("env.id=NoSuchTask-v0"), "env.id", "NoSuchTask"),
]  # fmt: skip

if os.geteuid() != 0:  # root reads a mode-000 file; /proc/self/mem covers "unreadable" then

    def _mode_000(tmp: Path) -> tuple[Path, list]:
        p = tmp / "locked.yaml"
        p.write_text("agent: {}\n")
        p.chmod(0)
        return p, []

    CASES.append(Case("mode-000", _mode_000, "", "cannot read recipe"))


def source_of(path: Path | None, items: list[str], key: str) -> str:
    """What the message must start with: the file, or the ``--set`` item that set ``key``."""
    for item in items:
        k = item.partition("=")[0]
        if key and (key == k or key.startswith(k + ".") or k.startswith(key + ".")):
            return f"--set {k}"
    return str(path) if path is not None else "<default recipe>"


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_refused_in_process_naming_file_and_key(case: Case, tmp_path: Path):
    path, items = case.make(tmp_path)
    with pytest.raises(InputError) as info:
        check_task(load_recipe(path, items))
    msg = str(info.value)
    assert msg.isprintable() and "\n" not in msg, msg
    assert msg.startswith(source_of(path, items, case.names) + ": "), msg
    if case.names:
        assert f": {case.names}: " in msg, msg
    assert case.says in msg, msg


def test_the_issues_memory_figure_against_a_fixed_machine(monkeypatch):
    """agent.memory=10000000 with 600 nodes needs 25.3 GiB (each node vector stored once):
    refused on a machine with 16."""
    import labrl.memory_budget as recipe_module

    monkeypatch.setattr(recipe_module, "available_memory_bytes", lambda: 16 * 2**30)
    with pytest.raises(InputError) as info:
        check_task(load_recipe(None, ["agent.memory=10000000"]))
    assert str(info.value) == (
        "--set agent.memory: agent.memory: the replay memory needs 25.3 GiB "
        "(10000000 transitions x 600 nodes); 16.0 GiB is available"
    )
    check_task(load_recipe(None, ["agent.memory=1000000"]))  # 2.5 GiB fits


def same_line(line: str) -> str:
    """A message with the machine's free memory (it moves between two calls) left out."""
    return re.sub(r"[0-9.]+ GiB is available", "N GiB is available", line)


def problems_of(name: str, code: int, stderr: str) -> list[str]:
    """What is wrong with a refusal: not exit 2, not one line, a traceback."""
    err = [ln for ln in stderr.splitlines() if ln.strip()]
    problems = [] if code == 2 else [f"{name}: exit {code}"]
    if len(err) != 1 or "Traceback" in stderr or not err[0].startswith("labrl: error: "):
        problems.append(f"{name}: stderr {stderr[-300:]!r}")
    return problems


def refusals(
    invoke: Callable[..., tuple[int, str]], path: Path, items: list[str], out: Path
) -> tuple[list[str], dict[str, str]]:
    """validate and run of one bad input: (what is wrong, each command's stderr)."""
    set_args = [a for item in items for a in ("--set", item)]
    runs = {
        "validate": invoke("validate", str(path), *set_args),
        "run": invoke("run", str(path), "--episodes", "1", "--out", str(out), *set_args),
    }
    problems = [p for name, (code, err) in runs.items() for p in problems_of(name, code, err)]
    lines = {name: same_line(err.strip()) for name, (code, err) in runs.items()}
    if lines["validate"] != lines["run"]:
        problems.append(f"validate and run differ: {lines}")
    if out.exists() and any(out.iterdir()):
        problems.append(f"--out holds {sorted(p.name for p in out.iterdir())}")
    return problems, lines


def in_process_cli(*args: str) -> tuple[int, str]:
    """The command line's own functions (typer's runner): exit code and stderr."""
    from typer.testing import CliRunner

    from labrl.cli import app

    res = CliRunner().invoke(app, list(args))
    return res.exit_code, res.stderr


def subprocess_cli(*args: str) -> tuple[int, str]:
    """The command line as a user runs it, in its own process (warnings as they come)."""
    res = subprocess.run(
        [sys.executable, "-m", "labrl.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )
    return res.returncode, res.stderr


@pytest.fixture(scope="module")
def default_recipe_file(tmp_path_factory) -> Path:
    """The packaged default as a file (``labrl validate`` takes a file)."""
    import yaml

    from labrl.recipe import DEFAULT_RECIPE

    p = tmp_path_factory.mktemp("default") / "default.yaml"
    p.write_text(yaml.safe_dump(DEFAULT_RECIPE))
    return p


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_validate_and_run_refuse_alike(case: Case, tmp_path: Path, default_recipe_file: Path):
    """validate and run exit 2 with the same one line, the in-process message; --out empty."""
    path, items = case.make(tmp_path)
    with pytest.raises(InputError) as info:
        check_task(load_recipe(path, items))
    file = path if path is not None else default_recipe_file
    if path is None:
        with pytest.raises(InputError) as info:
            check_task(load_recipe(file, items))
    problems, lines = refusals(in_process_cli, file, items, tmp_path / "out")
    assert not problems, problems
    assert lines["validate"] == same_line(f"labrl: error: {info.value}")


#: Cases whose refusal is about the process itself: a read that would block, memory, recursion.
PROCESS_CASES = ["fifo", "alias-bomb", "nesting-5000", "over-size", "memory-over-machine"]


def test_process_level_cases_through_the_real_command_line(
    tmp_path: Path, default_recipe_file: Path
):
    """The same, as subprocesses: a FIFO does not block, a bomb does not grow, no traceback."""
    jobs = []
    for case in (c for c in CASES if c.id in PROCESS_CASES):
        work = tmp_path / case.id
        work.mkdir()
        path, items = case.make(work)
        jobs.append((case.id, path or default_recipe_file, items, work / "out"))
    assert len(jobs) == len(PROCESS_CASES)
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda j: (j[0], refusals(subprocess_cli, *j[1:])[0]), jobs))
    failed = {cid: problems for cid, problems in results if problems}
    assert not failed, failed


# -- what stays valid ------------------------------------------------------------------
@pytest.mark.parametrize(
    "items",
    [
        ["env.kwargs.max_episode_steps=5"],
        ["env.kwargs.render_mode=null"],
        ["env.kwargs.disable_env_checker=true"],
        ["env.id=MountainCar-v0", "env.kwargs={goal_velocity: 0.5}"],  # a float for an int default
        ["env.obs_low=[-2, -3, -0.2, -3]", "env.obs_high=[2, 3, 0.2, 3]"],
        ["reservoir.mask_seed=null", "agent.learn_start=null", "backend.sim.adc_bits=null"],
    ],
)
def test_valid_task_arguments_pass_check_task(items: list[str]):
    recipe = load_recipe(None, items)
    check_task(recipe)
    if "env.kwargs.max_episode_steps=5" in items:
        from labrl.task import make_env

        env = make_env(recipe)
        assert env.spec.max_episode_steps == 5
        env.close()


def test_every_lab_config_passes_check_task():
    from tests.conftest import LAB_CONFIGS

    for path in sorted(LAB_CONFIGS.glob("*.yaml")):
        check_task(load_recipe(path))


def test_markup_in_a_message_is_printed_as_it_is(default_recipe_file: Path):
    item = "run.seed='[sweep] [/x]'"
    with pytest.raises(InputError) as info:
        load_recipe(default_recipe_file, [item])
    code, err = in_process_cli("validate", str(default_recipe_file), "--set", item)
    assert code == 2 and err.strip() == f"labrl: error: {info.value}"
