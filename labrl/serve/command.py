"""``labrl serve [DIR] [--host 127.0.0.1] [--port 8765]``: the live web view, until Ctrl-C.

Registered on the core's typer app by :func:`register` (labrl/cli.py). The
server is imported only when the command runs.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from labrl.cli_output import reports_errors


def register(app: typer.Typer) -> None:
    """Add ``serve`` to ``app``."""

    @app.command("serve")
    @reports_errors
    def serve(
        folder: Annotated[
            Path, typer.Argument(metavar="DIR", help="folder of runs and sweeps")
        ] = Path("runs"),
        host: Annotated[
            str, typer.Option(help="address to listen on; anything but loopback exposes the runs")
        ] = "127.0.0.1",
        port: Annotated[str, typer.Option(help="TCP port (0: any free port)")] = "8765",
    ) -> None:
        """A live web view of the runs and sweeps under DIR: curves, traces, sweep figures."""
        from labrl.serve.server import is_loopback, make_server, parse_port

        server = make_server(folder, host, parse_port(port))
        if not is_loopback(host):
            sys.stderr.write(
                f"labrl: warning: --host {host} is not loopback: anyone who can reach this "
                "machine can read these runs (there is no login)\n"
            )
        sys.stdout.write(f"labrl serve: {server.url} ({folder}); Ctrl-C stops\n")
        sys.stdout.flush()
        try:  # Ctrl-C, SIGTERM and SIGHUP end it as Interrupted (reports_errors)
            server.serve_forever(poll_interval=0.25)
        finally:
            server.server_close()
