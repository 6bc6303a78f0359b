"""``labrl emulate``: serve the emulated AWG70002A and DPO72304SX until Ctrl-C.

Contributed to the core's typer app through the ``labrl.commands`` entry point.
Bad arguments (a fault that does not parse, an address that is not on this
machine, a port in use) end with one line on stderr and exit code 2.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import os
import signal
import threading

import typer

from labrl.cli_output import reports_errors
from labrl.errors import InputError

from .faults import (
    BENCH_FAULT_KINDS,
    FAULT_KINDS,
    FaultSpecError,
    bench_faults_from_specs,
    faults_from_specs,
)
from .timing import PROFILES


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_host(host: str) -> None:
    """An IP address or ``localhost``: a name would be looked up (traffic off the machine)."""
    if host == "localhost":
        return
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise InputError(
            f"--host {host!r}: expected an IP address of this machine (e.g. 127.0.0.1) or localhost"
        ) from None


def _bind_error(host: str, awg_port: int, scope_port: int, exc: OSError) -> InputError:
    """One line for a listening socket that could not be bound."""
    name = getattr(exc, "server_name", "")
    port = {"awg": awg_port, "scope": scope_port}.get(name)
    if exc.errno == errno.EADDRINUSE and port is not None:
        return InputError(f"--{name}-port {port}: the port is in use on {host}")
    if exc.errno == errno.EADDRNOTAVAIL:
        return InputError(f"--host {host}: not an address of this machine")
    return InputError(f"cannot listen on {host} (ports {awg_port}, {scope_port}): {exc.strerror}")


def _cpu_list(cpus: set[int]) -> str:
    """``{0, 1, 2, 5}`` as ``0-2,5``."""
    runs: list[list[int]] = []
    for c in sorted(cpus):
        if runs and c == runs[-1][-1] + 1:
            runs[-1].append(c)
        else:
            runs.append([c])
    return ",".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)


def _pin_to_cpu(cpu: int) -> None:
    """Run this process on ``cpu`` only (``sched_setaffinity``): each thread it has (a
    library's native ones too), and, called before the servers start, every thread
    started later (servers, digitiser, noise), which inherits it."""
    if not hasattr(os, "sched_setaffinity"):
        raise InputError(f"--cpu {cpu}: this system cannot pin a process to one CPU")
    allowed = os.sched_getaffinity(0)
    if cpu not in allowed:
        raise InputError(f"--cpu {cpu}: not a CPU this process may run on ({_cpu_list(allowed)})")
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no /proc: this thread only
        threads = [0]
    for tid in threads:
        with contextlib.suppress(ProcessLookupError):  # the thread has ended since
            os.sched_setaffinity(tid, {cpu})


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


_FAULT_HELP = (
    "Inject a fault, INSTRUMENT.KIND=ARGS with INSTRUMENT awg or scope (repeatable; messages "
    "are counted per instrument from the start): "
    + "; ".join(f"{kind}={args}: {what}" for kind, (args, what) in FAULT_KINDS.items())
    + "; or a fault of the bench, by name: "
    + "; ".join(f"{name}: {what}" for name, what in BENCH_FAULT_KINDS.items())
    + ". E.g. --fault awg.slow-after=300:2.5, --fault no-trigger"
)


def register(app: typer.Typer) -> None:
    """Add the ``emulate`` command to ``app``."""

    @app.command()
    @reports_errors
    def emulate(
        host: str = typer.Option(
            "127.0.0.1",
            help="IP address to listen on (or localhost); anything but loopback exposes the bench.",
        ),
        awg_port: int = typer.Option(0, min=0, max=65535, help="AWG port (0: any free port)."),
        scope_port: int = typer.Option(0, min=0, max=65535, help="Scope port (0: any free port)."),
        seed: int = typer.Option(
            0,
            help="Seed of the detector noise and trigger jitter; the noise restarts from it at "
            "each new session, so runs with the same seeds give the same episodes.",
        ),
        timing: str = typer.Option(
            "none",
            metavar="|".join(PROFILES),
            help="Instrument timing model: none (as fast as this machine), lan (a well-tuned "
            "gigabit lab) or paper (about the paper's 0.5 s per one-trial step); "
            "docs/instrument_timing.md.",
        ),
        fault: list[str] = typer.Option(  # noqa: B006 - typer reads the default
            [], "--fault", metavar="INSTRUMENT.KIND=ARGS", help=_FAULT_HELP
        ),
        cpu: int | None = typer.Option(
            None,
            min=0,
            help="Run the emulator on this CPU only (Linux), as the instruments have "
            "processors of their own; labrl keeps the others (REPRODUCTION.md, Instrument "
            "time: what it changed on 2 cores).",
        ),
    ) -> None:
        """Serve an emulated AWG70002A and DPO72304SX (optical bench between them) until Ctrl-C."""
        from . import EmulatorConfig, start_emulator

        _check_host(host)
        if timing not in PROFILES:
            raise InputError(f"--timing {timing!r}: expected one of {', '.join(PROFILES)}")
        bench_faults, instrument_faults = bench_faults_from_specs(fault)
        try:
            faults = faults_from_specs(instrument_faults)
        except FaultSpecError as exc:
            raise InputError(f"--fault {exc.spec}: {exc}") from None
        config = EmulatorConfig(
            host=host,
            awg_port=awg_port,
            scope_port=scope_port,
            seed=seed,
            awg_faults=faults["awg"],
            scope_faults=faults["scope"],
            bench_faults=bench_faults,
            timing=timing,
        )
        if cpu is not None:
            _pin_to_cpu(cpu)
        try:
            emu = start_emulator(config)
        except OSError as exc:
            raise _bind_error(host, awg_port, scope_port, exc) from None
        stop = threading.Event()

        def _on_signal(signum, frame):  # noqa: ARG001 - signal handler signature
            stop.set()

        previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            if not _is_loopback(host):
                typer.echo(f"warning: listening on {host}: reachable from the network", err=True)
            typer.echo(f"AWG70002A:  {emu.awg_resource}")
            typer.echo(f"DPO72304SX: {emu.scope_resource}")
            typer.echo(f"timing: {timing}, seed: {seed}")
            if cpu is not None:
                typer.echo(f"cpu: {cpu}")
            for item in fault:
                typer.echo(f"fault: {item}")
            typer.echo(recipe_snippet(emu.awg_resource, emu.scope_resource))
            typer.echo("Serving; press Ctrl-C to stop.", err=True)
            while not stop.wait(0.2):
                pass
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
            emu.close()
        typer.echo("Emulator stopped.", err=True)
