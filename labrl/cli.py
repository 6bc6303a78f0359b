"""The ``labrl`` command line (DESIGN.md, "Command line").

Exit codes: 0 done, 1 runtime failure (instrument lost, diverged), 2 bad
input (recipe, arguments), 130 interrupted (Ctrl-C or SIGTERM). Commands of
other packages (``emulate``, ``calibrate``) come in through the entry-point
group ``labrl.commands``: each entry is ``register(app: typer.Typer)``.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from labrl.backend import ReservoirBackend
from labrl.errors import Error, InputError
from labrl.lifecycle import run_with_cleanup
from labrl.recipe import Recipe, load_recipe

COMMAND_GROUP = "labrl.commands"

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Online reinforcement learning on a photonic reservoir computer.",
    pretty_exceptions_enable=False,
)
err_console = Console(stderr=True)
console = Console()

F = TypeVar("F", bound=Callable[..., Any])


def fail(exc: Error) -> typer.Exit:
    """Print ``exc`` as one line on stderr and return the Exit to raise."""
    err_console.print(f"[bold red]labrl: error:[/] {exc}", highlight=False, soft_wrap=True)
    return typer.Exit(exc.exit_code)


def reports_errors(fn: F) -> F:
    """Turn labrl errors into a one-line message and their exit code; Ctrl-C into 130."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except Error as exc:
            raise fail(exc) from None
        except KeyboardInterrupt:
            err_console.print("labrl: interrupted")
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


# -- progress -------------------------------------------------------------------
class EpisodeProgress:
    """Rich progress bar: episode, return, 100-episode average, epsilon, steps/s."""

    def __init__(self, total: int, done: int, quiet: bool):
        self.quiet = quiet
        self.returns: list[float] = []
        self.t0 = time.perf_counter()
        self.steps0: int | None = None
        self.progress = Progress(
            TextColumn("[bold]episode"),
            MofNCompleteColumn(),
            BarColumn(bar_width=12),
            TextColumn("{task.fields[stats]}"),
            TimeElapsedColumn(),
            console=err_console,
            disable=quiet,
            transient=False,
        )
        self.task = self.progress.add_task("train", total=total, completed=done, stats="")

    def __enter__(self) -> EpisodeProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)

    def __call__(self, row: dict[str, Any]) -> None:
        from labrl.loop import ma100_last

        self.returns.append(float(row["return"]))
        if self.steps0 is None:
            self.steps0 = int(row["total_steps"]) - int(row["steps"])
        rate = (int(row["total_steps"]) - self.steps0) / max(time.perf_counter() - self.t0, 1e-9)
        stats = (
            f"return {float(row['return']):6.1f} avg100 {ma100_last(self.returns):6.1f} "
            f"eps {float(row['epsilon']):.3f} {rate:,.0f} steps/s"
        )
        self.progress.update(self.task, completed=int(row["episode"]), stats=stats)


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
    message and the summary; returns the exit code."""
    progress = EpisodeProgress(total or recipe.run.episodes, done, quiet)
    outcome = run_with_cleanup(recipe, out, body, progress=progress, **kw)
    run_dir = outcome.run_dir
    if outcome.message:
        where = f" ({run_dir.path})" if run_dir is not None else ""
        err_console.print(
            f"[bold red]labrl:[/] {outcome.message}{where}", highlight=False, soft_wrap=True
        )
    if outcome.summary is not None and (not quiet or outcome.code == 0):
        summary = outcome.summary
        console.print(
            f"{run_dir.path}  solved_at={summary.get('solved_at')}  "
            f"best_ma100={summary.get('best_ma100')}  status={summary.get('status')}",
            highlight=False,
            soft_wrap=True,
        )
    return outcome.code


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
    from labrl.loop import train
    from labrl.runs import RunDirectory

    if resume is not None:
        if recipe is not None or seed is not None or backend is not None:
            raise InputError(
                "--resume takes the recipe of the run; give no RECIPE, --seed or --backend"
            )
        run_dir = RunDirectory.open(resume)
        bad = [s for s in (set_ or []) if not s.split("=")[0].startswith("backend.")]
        if bad:
            raise InputError(
                f"--resume: only backend.* keys may change (e.g. addresses), not {bad[0]}"
            )
        rec = load_recipe(run_dir.recipe_path, _overrides(set_, None, episodes, None))
        state = run_dir.load_state()
        done = 0 if state is None else int(state["episode"])
        if done >= rec.run.episodes:
            console.print(f"{run_dir.path}: already has {done} episodes; nothing to do")
            raise typer.Exit(0)
        run_dir.write_recipe(rec.to_yaml())
    else:
        rec = load_recipe(recipe, _overrides(set_, backend, episodes, seed))
        run_dir, done = None, 0

    def body(be: ReservoirBackend, rd: RunDirectory, progress: EpisodeProgress) -> dict:
        return train(rec, be, rd, on_episode=progress, resume=resume is not None)

    code = execute(rec, out, quiet, body, run_dir=run_dir, done=done)
    raise typer.Exit(code)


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
    from labrl.runs import RunDirectory

    source = RunDirectory.open(run_dir)
    rec = load_recipe(source.recipe_path, _overrides(set_, backend, None, None))
    ep, weights = source.load_checkpoint(checkpoint)

    def body(be: ReservoirBackend, rd: RunDirectory, progress: EpisodeProgress) -> dict:
        return evaluate(rec, be, weights, rd, episodes, epsilon, on_episode=progress)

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
    from labrl.runs import RunDirectory
    from labrl.task import reward_threshold

    dirs = [RunDirectory.open(p) for p in run_dirs]
    recipes = [load_recipe(d.recipe_path) for d in dirs]
    curves = [(d.path.name, d.returns()) for d in dirs]
    if out is None:
        out = dirs[0].plot_path if len(dirs) == 1 else Path("rewards.png")
    plot_rewards(curves, out, title=title, threshold=reward_threshold(recipes[0].env.id))
    console.print(str(out))


@app.command()
@reports_errors
def bench(
    backend: Annotated[str | None, typer.Option(help="only this backend's figures")] = None,
    json_: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    quick: Annotated[bool, typer.Option(help="fewer repeats (a smoke run)")] = False,
) -> None:
    """Time the hot paths on this machine (medians over repeats after a warm-up)."""
    from labrl.bench import collect

    results = collect(backend, quick)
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


def _register_core_commands() -> None:
    from labrl.sweep import register_sweep  # imports this module: register after it is built

    register_sweep(app)


_register_core_commands()


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
