"""``labrl doctor`` and ``labrl calibrate``: their command lines (entry points ``labrl.commands``).

Only the arguments live here: the instrument code (PyVISA, scipy's fit,
matplotlib) is imported when a command runs, so every other ``labrl``
command starts without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from labrl.cli_output import reports_errors
from labrl.errors import InputError

DEFAULT_CALIBRATION_FILE = "awg_osc_calibration.json"

RecipeArg = Annotated[Path, typer.Argument(help="recipe YAML with backend.awg_osc")]
SetOption = Annotated[list[str] | None, typer.Option("--set", help="override one recipe key")]


def register_doctor(app: typer.Typer) -> None:
    """Add ``labrl doctor`` (:mod:`drivers.doctor`) to the command line."""

    @app.command("doctor")
    @reports_errors
    def doctor(recipe: RecipeArg, set_: SetOption = None) -> None:
        """Check a new bench: identity, limits, wiring, fresh waveform, segments, timing."""
        from drivers.doctor import Doctor
        from labrl.recipe import load_recipe

        rec = load_recipe(recipe, list(set_ or []))
        if rec.backend.kind != "awg-osc":
            raise InputError(
                f"{recipe}: backend.kind is {rec.backend.kind!r}; labrl doctor checks an awg-osc "
                "bench (set backend.kind=awg-osc and its instruments' resources)"
            )
        checks = Doctor(rec, echo=typer.echo).run()
        failed = [c.name for c in checks if c.status == "FAIL"]
        skipped = sum(c.status == "SKIP" for c in checks)
        if failed or skipped:
            not_run = f" ({skipped} not run)" if skipped else ""
            typer.echo(f"{len(failed)} check(s) failed: {', '.join(failed)}{not_run}")
            raise typer.Exit(1)
        typer.echo(f"all {len(checks)} checks passed")


def register_calibrate(app: typer.Typer) -> None:
    """Add ``labrl calibrate`` (:mod:`drivers.calibrate`) to the command line."""

    @app.command("calibrate")
    @reports_errors
    def calibrate(
        recipe: RecipeArg,
        set_: SetOption = None,
        out: Annotated[
            Path | None,
            typer.Option(
                help=f"calibration file (default: calibration_file or {DEFAULT_CALIBRATION_FILE})"
            ),
        ] = None,
        levels: Annotated[int, typer.Option(min=5, max=200, help="staircase levels")] = 25,
        repeats: Annotated[int, typer.Option(min=1, max=1000, help="captures averaged")] = 8,
        bias_tolerance: Annotated[
            float, typer.Option(min=0.0, help="warn beyond this bias drift, rad")
        ] = 0.1,
    ) -> None:
        """Measure the AWG-to-scope delay and the MZM transfer (V_pi, bias); write the file."""
        from drivers.calibrate import run_calibration
        from labrl.recipe import load_recipe

        rec = load_recipe(recipe, list(set_ or []))
        settings = rec.backend_settings("awg-osc")
        path = out or Path(settings.calibration_file or DEFAULT_CALIBRATION_FILE)
        run_calibration(rec, path, levels, repeats, bias_tolerance, echo=typer.echo)
