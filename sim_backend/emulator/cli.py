"""``labrl emulate``: serve the emulated AWG70002A and DPO72304SX until Ctrl-C.

Contributed to the core's typer app through the ``labrl.commands`` entry point.
"""

from __future__ import annotations

import ipaddress
import signal
import threading

import typer

from labrl.errors import InputError


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def recipe_snippet(awg_resource: str, scope_resource: str) -> str:
    """The recipe lines that point the ``awg-osc`` backend at the emulator."""
    return (
        "backend:\n"
        "  kind: awg-osc\n"
        "  awg_osc:\n"
        f'    awg: {{resource: "{awg_resource}"}}\n'
        f'    scope: {{resource: "{scope_resource}"}}\n'
        "# or on the command line:\n"
        f"#   --set backend.awg_osc.awg.resource={awg_resource} "
        f"--set backend.awg_osc.scope.resource={scope_resource}"
    )


def register(app: typer.Typer) -> None:
    """Add the ``emulate`` command to ``app``."""

    @app.command()
    def emulate(
        host: str = typer.Option(
            "127.0.0.1", help="Address to listen on; anything but loopback exposes the bench."
        ),
        awg_port: int = typer.Option(0, min=0, max=65535, help="AWG port (0: any free port)."),
        scope_port: int = typer.Option(0, min=0, max=65535, help="Scope port (0: any free port)."),
        seed: int = typer.Option(0, help="Seed of the detector noise and trigger jitter."),
    ) -> None:
        """Serve an emulated AWG70002A and DPO72304SX (optical bench between them) until Ctrl-C."""
        from . import EmulatorConfig, start_emulator

        config = EmulatorConfig(host=host, awg_port=awg_port, scope_port=scope_port, seed=seed)
        try:
            emu = start_emulator(config)
        except OSError as e:
            raise InputError(
                f"cannot listen on {host} (ports {awg_port}, {scope_port}): {e}"
            ) from e
        stop = threading.Event()

        def _on_signal(signum, frame):  # noqa: ARG001 - signal handler signature
            stop.set()

        previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            if not _is_loopback(host):
                typer.echo(f"warning: listening on {host}: reachable from the network", err=True)
            typer.echo(f"AWG70002A:  {emu.awg_resource}")
            typer.echo(f"DPO72304SX: {emu.scope_resource}")
            typer.echo(recipe_snippet(emu.awg_resource, emu.scope_resource))
            typer.echo("Serving; press Ctrl-C to stop.", err=True)
            while not stop.wait(0.2):
                pass
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
            emu.close()
        typer.echo("Emulator stopped.", err=True)
