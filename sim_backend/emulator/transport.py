"""Raw-socket SCPI servers, as the instruments' socket servers speak it.

One :class:`InstrumentServer` per instrument, each with its own accept thread
and one thread per connection, so a ``*OPC?`` that blocks on the scope never
holds up the AWG. Messages end with ``\\n``; IEEE 488.2 definite-length
blocks are read by their length (a payload may contain ``\\n`` or ``;``). A
block that stops short of its announced length and then stays silent for
``block_timeout_s`` is discarded with error -161 instead of hanging the
connection. Every accepted socket gets ``TCP_NODELAY``: with Nagle's
algorithm on, a short reply can wait for the peer's delayed ACK (tens of ms).

Timing: with an active :class:`~.timing.TimingProfile` on the instrument, a
message is answered (or the next one read) no earlier than its modelled cost
after it arrived (:mod:`.timing`). ``on_session`` (if set) is called when a
client connects while no other client is connected.
"""

from __future__ import annotations

import contextlib
import itertools
import select
import socket
import threading
import time
from typing import Any

from .faults import FaultConfig, FaultState
from .scpi import BlockBytes, ScpiInstrument, frame_message

#: Largest input buffer before the message is discarded (-363), bytes.
MAX_INPUT_BYTES = 512 * 1024 * 1024


class Connection:
    """One client connection; ``gone()`` lets a blocking ``*OPC?`` notice a hang-up."""

    def __init__(self, sock: socket.socket, server: InstrumentServer, number: int = 0):
        self.sock = sock
        self.server = server
        #: Sessions are numbered from 1 in the order they connect.
        self.number = number

    def gone(self) -> bool:
        """True if the client closed the connection or the server is stopping."""
        if self.server._stop.is_set():
            return True
        try:
            r, _, _ = select.select([self.sock], [], [], 0)
            if r:
                return self.sock.recv(1, socket.MSG_PEEK) == b""
        except (OSError, ValueError):
            return True
        return False


class InstrumentServer:
    """Serves one :class:`ScpiInstrument` on ``host:port`` (port 0: ephemeral).

    Attributes:
        instrument: the instrument model; its attributes are also reachable on
            the server (``server.run_state`` is ``server.instrument.run_state``).
        command_log: received program messages, blocks abbreviated
            (``'#<6000 float32>'``), in the order they were executed.
        session_log: the same as (session number, message): one thread serves each
            session, so a closed session's last messages may execute after a newer
            session's first ones.
        faults: the :class:`FaultConfig` in force; assigning re-arms one-shots.
    """

    def __init__(
        self,
        instrument: ScpiInstrument,
        host: str = "127.0.0.1",
        port: int = 0,
        faults: FaultConfig | None = None,
        block_timeout_s: float = 0.5,
        name: str = "instrument",
    ):
        self.instrument = instrument
        self.host = host
        self.name = name
        self.block_timeout_s = block_timeout_s
        self.command_log: list[str] = []
        self.session_log: list[tuple[int, str]] = []
        self._session_numbers = itertools.count(1)
        #: Called (no arguments) when a client connects while no other is connected.
        self.on_session: Any = None
        self._faults = FaultState(faults or FaultConfig())
        self._stop = threading.Event()
        self._lsock: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._conns: set[socket.socket] = set()
        self._conns_lock = threading.Lock()
        self._log_lock = threading.Lock()
        self.port = port
        self._listen()

    # -- attribute pass-through to the model --------------------------------
    def __getattr__(self, name: str) -> Any:
        inst = self.__dict__.get("instrument")
        if inst is None:
            raise AttributeError(name)
        return getattr(inst, name)

    @property
    def faults(self) -> FaultConfig:
        """The fault configuration in force."""
        return self._faults.config

    @faults.setter
    def faults(self, config: FaultConfig) -> None:
        self._faults = FaultState(config)

    @property
    def resource(self) -> str:
        """The VISA resource string, ``TCPIP0::<host>::<port>::SOCKET``."""
        return f"TCPIP0::{self.host}::{self.port}::SOCKET"

    # -- life cycle ---------------------------------------------------------
    def _listen(self) -> None:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        lsock = socket.socket(family, socket.SOCK_STREAM)
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lsock.bind((self.host, self.port))
        except OSError as exc:
            lsock.close()
            exc.server_name = self.name  # which of the servers could not listen
            raise
        lsock.listen(8)
        lsock.settimeout(0.2)
        self.port = lsock.getsockname()[1]
        self._lsock = lsock
        self._stop.clear()
        t = threading.Thread(target=self._accept_loop, name=f"{self.name}-accept", daemon=True)
        self._threads = [t]
        t.start()

    def close(self) -> None:
        """Stop listening and drop every connection."""
        self._stop.set()
        if self._lsock is not None:
            with contextlib.suppress(OSError):
                self._lsock.close()
            self._lsock = None
        with self._conns_lock:
            conns = list(self._conns)
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        with self.instrument.lock:
            self.instrument.changed.notify_all()
        for t in list(self._threads):
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads = []

    def kill(self) -> None:
        """A dead instrument: stop listening (connections refused), drop clients."""
        self.close()

    def revive(self, power_cycle: bool = True) -> None:
        """Listen again on the same port; by default as after a power cycle (defaults, PON)."""
        if self._lsock is not None:
            return
        if power_cycle:
            self.instrument.power_on()
        self._listen()

    # -- threads ------------------------------------------------------------
    def _accept_loop(self) -> None:
        lsock = self._lsock
        while not self._stop.is_set() and lsock is not None:
            try:
                sock, _ = lsock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._conns_lock:
                first = not any(_open(s) for s in self._conns)
                self._conns.add(sock)
            if first and self.on_session is not None:
                self.on_session()
            t = threading.Thread(
                target=self._serve, args=(sock,), name=f"{self.name}-conn", daemon=True
            )
            self._threads.append(t)
            t.start()

    def _serve(self, sock: socket.socket) -> None:
        conn = Connection(sock, self, next(self._session_numbers))
        buf = bytearray()
        need = 0  # bytes the buffer must hold before framing is worth retrying
        in_block = False
        last_rx = time.monotonic()
        sock.settimeout(0.2)
        try:
            while not self._stop.is_set():
                if len(buf) >= need and buf:
                    fr = frame_message(buf)
                    if fr.end is not None:
                        msg = bytes(buf[: fr.end])
                        del buf[: fr.end + 1]
                        need, in_block = 0, False
                        if not self._handle(conn, msg):
                            return
                        continue
                    in_block = fr.block_end is not None
                    need = fr.block_end if in_block else len(buf) + 1
                try:
                    data = sock.recv(1 << 20)
                except TimeoutError:
                    if in_block and time.monotonic() - last_rx > self.block_timeout_s:
                        self.instrument.push_error(
                            -161,
                            f"Invalid block data; block shorter than its header, "
                            f"{len(buf)} bytes discarded",
                        )
                        note = f"<truncated message: {len(buf)} bytes discarded>"
                        with self._log_lock:
                            self.command_log.append(note)
                            self.session_log.append((conn.number, note))
                        buf.clear()
                        need, in_block = 0, False
                    continue
                if not data:
                    return
                buf += data
                last_rx = time.monotonic()
                if len(buf) > MAX_INPUT_BYTES:
                    self.instrument.push_error(-363, "Input buffer overrun")
                    buf.clear()
                    need, in_block = 0, False
        except (ConnectionAbortedError, ConnectionResetError, BrokenPipeError, OSError):
            return
        finally:
            with self._conns_lock:
                self._conns.discard(sock)
            with contextlib.suppress(OSError):
                sock.close()

    def _handle(self, conn: Connection, msg: bytes) -> bool:
        """Execute one message and send its reply; False if the connection must end."""
        state = self._faults
        state.receive()
        t_arrived = time.monotonic()
        parts, log = self.instrument.execute(msg, conn)
        with self._log_lock:  # both logs in one order
            self.command_log.append(log)
            self.session_log.append((conn.number, log))
        injected = state.take_error()
        if injected is not None:
            self.instrument.push_error(*injected)
        timing = self.instrument.timing
        charged = self.instrument.take_charge()
        if timing.active:
            out = sum(len(p) + 1 for p in parts)
            cost = timing.message_latency_s + timing.transfer_s(len(msg) + 1 + out) + charged
            wait_s = t_arrived + cost - time.monotonic()
            if wait_s > 0:
                time.sleep(wait_s)
        if parts:
            delay_s = state.reply_delay_s()
            if delay_s > 0:
                time.sleep(delay_s)
            reply = b";".join(parts) + b"\n"
            if any(isinstance(p, BlockBytes) for p in parts) and state.take_truncate():
                reply = _truncate(parts)
            # blocking send: a slow reader of a large block must not be dropped by the
            # receive poll timeout; kill() still ends it by shutting the socket down
            conn.sock.settimeout(None)
            try:
                conn.sock.sendall(reply)
            finally:
                conn.sock.settimeout(0.2)
        if state.take_drop():
            with contextlib.suppress(OSError):
                conn.sock.shutdown(socket.SHUT_RDWR)
            return False
        return True


def _open(sock: socket.socket) -> bool:
    """False once the peer has closed ``sock`` (EOF waiting) or it is unusable."""
    try:
        r, _, _ = select.select([sock], [], [], 0)
        return not (r and sock.recv(1, socket.MSG_PEEK) == b"")
    except (OSError, ValueError):
        return False


def _truncate(parts: list[bytes]) -> bytes:
    """The reply cut in the middle of its first block (no terminator)."""
    out = []
    for p in parts:
        if isinstance(p, BlockBytes):
            out.append(p[: max(1, len(p) // 2)])
            break
        out.append(p + b";")
    return b"".join(out)
