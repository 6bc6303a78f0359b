"""The ``labrl`` command line (docs/design.md, "Command line").

Exit codes: 0 done, 1 runtime failure (instrument lost, diverged, a full
disk, a run or instrument owned by another process), 2 bad input (recipe,
arguments), 130 interrupted (Ctrl-C, SIGTERM or SIGHUP). Every error is one plain
line on stderr, ``labrl: error: ...`` (no markup: brackets are kept).
Commands of other packages (``emulate``, ``calibrate``) come in through the
entry-point group ``labrl.commands``: each entry is ``register(app: typer.Typer)``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated, Any

import typer

from labrl.backend import ReservoirBackend
from labrl.cli_output import console, err_console, fail, reports_errors, say
from labrl.errors import Error, InputError
from labrl.lifecycle import Outcome, finish_run, run_with_cleanup
from labrl.progress import EpisodeProgress
from labrl.recipe import Recipe, load_recipe
from labrl.runs import RunDirectory

COMMAND_GROUP = "labrl.commands"

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Online reinforcement learning on a photonic reservoir computer.",
    pretty_exceptions_enable=False,
)


# -- global options --------------------------------------------------------------
def _print_version(value: bool) -> None:
    if value:
        from labrl import __version__

        console.print(f"labrl {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def global_options(
    version: Annotated[
        bool,
        typer.Option("--version", is_eager=True, callback=_print_version, help="print the version"),
    ] = False,
    log_level: Annotated[
        str, typer.Option(help="debug | info | warning | error (debug: every SCPI command)")
    ] = "warning",
    log_file: Annotated[
        Path | None, typer.Option(help="also append log lines to this file")
    ] = None,
) -> None:
    from labrl.logs import configure

    try:
        configure(log_level, log_file)
    except Error as exc:
        raise fail(exc) from None


# -- reporting a run -----------------------------------------------------------
def execute(
    recipe: Recipe,
    out: Path,
    quiet: bool,
    body: Callable[..., Any],
    done: int = 0,
    total: int | None = None,
    **kw: Any,
) -> int:
    """:func:`labrl.lifecycle.run_with_cleanup` with a progress display, then report the
    message (one line on stderr) and the summary; returns the exit code."""
    progress = EpisodeProgress(total or recipe.run.episodes, done, quiet, err_console)
    outcome = run_with_cleanup(recipe, out, body, progress=progress, **kw)
    report(outcome, quiet)
    return outcome.code


def report(outcome: Outcome, quiet: bool) -> None:
    """The outcome's message as one line on stderr (``labrl: error: ...`` unless interrupted),
    then the summary line on stdout (unless ``quiet`` and failed)."""
    run_dir = outcome.run_dir
    if outcome.message:
        where = ""
        if run_dir is not None and str(run_dir.path) not in outcome.message:
            where = f" ({run_dir.path})"
        interrupted = outcome.status == "interrupted" and outcome.code == 130
        prefix = "labrl: " if interrupted else "labrl: error: "
        say(err_console, f"{outcome.message}{where}", prefix)
    if outcome.summary is not None and (not quiet or outcome.code == 0):
        say(console, summary_line(run_dir, outcome.summary))


def summary_line(run_dir: Any, summary: dict[str, Any]) -> str:
    return (
        f"{run_dir.path}  solved_at={summary.get('solved_at')}  "
        f"best_ma100={summary.get('best_ma100')}  status={summary.get('status')}"
    )


# -- commands -------------------------------------------------------------------
RecipeArg = Annotated[
    Path | None, typer.Argument(help="recipe YAML (default: packaged CartPole-v0 on sim)")
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="override one recipe key, e.g. reservoir.input_bias=0.0"),
]
BackendOpt = Annotated[
    str | None, typer.Option("--backend", help="sim | dde | awg-osc (= --set backend.kind=...)")
]
OutOpt = Annotated[Path, typer.Option("--out", help="parent folder of the run directory")]
QuietOpt = Annotated[bool, typer.Option("--quiet", help="no progress display")]


def _overrides(
    set_: list[str] | None, backend: str | None, episodes: int | None, seed: int | None
) -> list[str]:
    items = list(set_ or [])
    if backend is not None:
        items.append(f"backend.kind={backend}")
    if episodes is not None:
        items.append(f"run.episodes={episodes}")
    if seed is not None:
        items.append(f"run.seed={seed}")
    return items


@app.command()
@reports_errors
def run(
    recipe: RecipeArg = None,
    backend: BackendOpt = None,
    episodes: Annotated[int | None, typer.Option(help="training episodes")] = None,
    seed: Annotated[int | None, typer.Option(help="run seed")] = None,
    out: OutOpt = Path("runs"),
    set_: SetOpt = None,
    resume: Annotated[
        Path | None, typer.Option(help="continue this run directory to --episodes")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Train the readout online (Algorithm 1) and record the run."""
    if resume is None:
        rec = load_recipe(recipe, _overrides(set_, backend, episodes, seed))
        raise typer.Exit(execute(rec, out, quiet, _train_body(rec, False)))
    if recipe is not None or seed is not None or backend is not None:
        raise InputError(
            "--resume takes the recipe of the run; give no RECIPE, --seed or --backend"
        )
    raise typer.Exit(_resume(resume, set_, episodes, quiet))


def _train_body(rec: Recipe, resume: bool) -> Callable[..., dict]:
    from labrl.loop import train

    def body(be: ReservoirBackend, rd: RunDirectory, progress: EpisodeProgress) -> dict:
        return train(rec, be, rd, on_episode=progress, resume=resume)

    return body


def _resume(path: Path, set_: list[str] | None, episodes: int | None, quiet: bool) -> int:
    """``labrl run --resume PATH``: continue the run on its backend, as its owner.

    Only ``backend.*`` keys (not ``backend.kind``) and ``--episodes`` may
    change; recipe.yaml is rewritten only if one of them does. A run whose
    state already has every episode gets its missing summary.json and
    rewards.png (a kill after the last state save); otherwise nothing to do.
    """
    run_dir = RunDirectory.open(path)
    bad = [s for s in (set_ or []) if not s.split("=")[0].startswith("backend.")]
    if bad:
        raise InputError(f"--resume: only backend.* keys may change (e.g. addresses), not {bad[0]}")
    started = load_recipe(run_dir.recipe_path)
    rec = load_recipe(run_dir.recipe_path, _overrides(set_, None, episodes, None))
    if rec.backend.kind != started.backend.kind:
        raise InputError(
            f"--resume: the run continues on the backend it started on ({started.backend.kind}), "
            f"not {rec.backend.kind}; start a new run for that"
        )
    with run_dir.owned():  # a second owner is refused here, before anything is read or written
        state = run_dir.load_state()
        done = 0 if state is None else int(state["episode"])
        del state
        if done >= rec.run.episodes:
            summary = run_dir.read_summary()
            if (
                summary.get("status") == "completed"
                and summary.get("episodes") == done
                and run_dir.plot_path.is_file()
            ):
                say(console, f"{run_dir.path}: already has {done} episodes; nothing to do")
                return 0
            run_dir.truncate_episodes(done)
            summary = finish_run(run_dir, rec, "completed")
            say(console, summary_line(run_dir, summary))
            return 0
        run_dir.write_recipe(rec.to_yaml())
        return execute(rec, path, quiet, _train_body(rec, True), run_dir=run_dir, done=done)


@app.command("eval")
@reports_errors
def eval_(
    run_dir: Annotated[Path, typer.Argument(help="a run directory made by labrl run")],
    checkpoint: Annotated[
        int | None, typer.Option(help="episode whose weights to freeze (default: latest)")
    ] = None,
    episodes: Annotated[int, typer.Option(min=1, help="evaluation episodes")] = 100,
    backend: BackendOpt = None,
    epsilon: Annotated[
        float | None, typer.Option(min=0.0, max=1.0, help="default: agent.eval_epsilon")
    ] = None,
    out: OutOpt = Path("runs"),
    set_: SetOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Play frozen readout weights of a run (no learning; the paper's Fig. 4c)."""
    from labrl.loop import evaluate
    from labrl.readout import load_center

    source = RunDirectory.open(run_dir)
    rec = load_recipe(source.recipe_path, _overrides(set_, backend, None, None))
    ep, weights = source.load_checkpoint(checkpoint)
    center = load_center(source.path)  # the run's readout centre, never measured again
    if center is None and rec.agent.readout != "paper":
        raise InputError(
            f"{source.path}: agent.readout is {rec.agent.readout!r} but the run has no "
            "readout.npz (its measured centre)"
        )

    def body(be: ReservoirBackend, rd: RunDirectory, progress: EpisodeProgress) -> dict:
        return evaluate(rec, be, weights, rd, episodes, epsilon, progress, center)

    meta = {"evaluates": str(source.path), "checkpoint_episode": ep, "frozen_weights": True}
    code = execute(rec, out, quiet, body, name=f"{rec.name}-eval-ep{ep}", meta=meta, total=episodes)
    raise typer.Exit(code)


@app.command()
@reports_errors
def validate(
    recipe: Annotated[Path, typer.Argument(help="recipe YAML")],
    set_: SetOpt = None,
) -> None:
    """Check a recipe, build its task (without running it) and print the recipe fully resolved."""
    from labrl.task import check_task

    rec = load_recipe(recipe, list(set_ or []))
    check_task(rec)  # the checks `labrl run` and `labrl sweep` make before anything is created
    sys.stdout.write(rec.to_yaml())


@app.command()
@reports_errors
def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="one or several run directories")],
    out: Annotated[Path | None, typer.Option(help="figure file (.png, .svg, .pdf)")] = None,
    title: Annotated[str | None, typer.Option(help="figure title")] = None,
) -> None:
    """Reward per episode with the 100-episode moving average, one or several runs overlaid."""
    from labrl.plots import plot_rewards
    from labrl.task import reward_threshold

    dirs = [RunDirectory.open(p) for p in run_dirs]
    recipes = [load_recipe(d.recipe_path) for d in dirs]
    curves = [(d.path.name, d.returns()) for d in dirs]
    if out is None:
        out = dirs[0].plot_path if len(dirs) == 1 else Path("rewards.png")
    plot_rewards(curves, out, title=title, threshold=reward_threshold(recipes[0].env.id))
    say(console, str(out))


@app.command()
@reports_errors
def bench(
    backend: Annotated[str | None, typer.Option(help="only this backend's figures")] = None,
    json_: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    quick: Annotated[bool, typer.Option(help="fewer repeats (a smoke run)")] = False,
    timing: Annotated[
        str,
        typer.Option(
            help="instrument timing of the emulator the awg-osc figures use: none, lan or paper "
            "(docs/instrument_timing.md)"
        ),
    ] = "none",
) -> None:
    """Time the hot paths on this machine (medians over repeats after a warm-up)."""
    import os

    from labrl.bench import collect

    if timing not in ("none", "lan", "paper"):
        raise fail(InputError(f"--timing {timing!r}: expected none, lan or paper"))
    previous = os.environ.get("LABRL_TIMING")
    os.environ["LABRL_TIMING"] = timing  # read by the awg-osc figures (benchmarks.awg_osc)
    try:
        results = collect(backend, quick)
    finally:
        if previous is None:
            os.environ.pop("LABRL_TIMING", None)
        else:
            os.environ["LABRL_TIMING"] = previous
    if json_:
        sys.stdout.write(json.dumps(results, indent=2) + "\n")
        return
    from rich.table import Table

    table = Table(title="labrl bench (this machine)")
    for col in ("figure", "median", "min", "max", "unit"):
        table.add_column(col, justify="left" if col in {"figure", "unit"} else "right")
    for name, fig in results.items():
        table.add_row(
            name, f"{fig['median']:.4g}", f"{fig['min']:.4g}", f"{fig['max']:.4g}", fig["unit"]
        )
    console.print(table)


def _load_plugin_commands() -> None:
    for ep in entry_points(group=COMMAND_GROUP):
        try:
            ep.load()(app)
        except Exception as exc:  # a broken plugin must not take the CLI down
            _register_unavailable(ep.name, f"{ep.value} failed to load: {exc}")


def _register_unavailable(name: str, reason: str) -> None:
    @app.command(
        name,
        help=f"(unavailable: {reason})",
        context_settings={"ignore_unknown_options": True, "allow_extra_args": True},
    )
    def unavailable() -> None:
        raise fail(InputError(f"command {name!r} is unavailable: {reason}"))


_load_plugin_commands()


# -- sweep commands (labrl.sweep) -------------------------------------------------
@app.command("sweep")
@reports_errors
def sweep(
    recipe: RecipeArg = None,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            help="KEY=V1,V2,... or KEY=start:stop:step (stop included); repeat for a product",
        ),
    ] = None,
    trials: Annotated[
        int | None, typer.Option(help="seeds per grid point: run.seed = 0..N-1 (default 10)")
    ] = None,
    seeds: Annotated[
        str | None, typer.Option(help="explicit seeds instead, e.g. 0,1,2 or 10:19:1")
    ] = None,
    episodes: Annotated[int | None, typer.Option(help="training episodes per trial")] = None,
    out: Annotated[Path, typer.Option(help="sweep folder: trials.csv, trials/, sweep.png")] = Path(
        "sweep"
    ),
    scheduler: Annotated[
        str | None,
        typer.Option(help="address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786"),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            min=0, help="LocalCluster worker processes (default: cores); 0: one at a time, here"
        ),
    ] = None,
    retries: Annotated[
        int, typer.Option(min=0, help="runs again a trial whose worker died, this often")
    ] = 2,
    lockstep: Annotated[
        int,
        typer.Option(min=1, help="train up to K seeds of a grid point together in one task"),
    ] = 1,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override one recipe key for every trial")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Run a grid of recipe values x seeds on Dask; collect DIR/trials.csv (Fig. 5)."""
    from labrl.sweep import plan_sweep, run_sweep

    plan = plan_sweep(recipe, grid or [], out, trials, seeds, set_ or [], episodes)
    code = run_sweep(plan, scheduler, workers, retries, quiet, lockstep=lockstep)
    raise typer.Exit(code)


@app.command("sweep-plot")
@reports_errors
def sweep_plot(
    sweep_dir: Annotated[Path, typer.Argument(help="a folder made by labrl sweep")],
    x: Annotated[str | None, typer.Option(help="grid key on the x axis (default: first)")] = None,
    curve: Annotated[
        str | None, typer.Option(help="grid key, one curve per value (default: second)")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="figure file .png/.svg/.pdf (default: DIR/sweep.png)")
    ] = None,
    title: Annotated[str | None, typer.Option(help="figure title")] = None,
) -> None:
    """Best 100-episode average against a grid key, min/max over trials (Fig. 5a/5b)."""
    from labrl.sweep import plot_sweep_dir

    path = plot_sweep_dir(sweep_dir, out, x=x, curve=curve, title=title)
    sys.stdout.write(f"{path}\n")


# -- end of sweep commands ------------------------------------------------------------


def _register_serve() -> None:
    from labrl.serve.command import register as register_serve

    register_serve(app)


_register_serve()


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
