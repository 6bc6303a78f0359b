"""A plain-socket SCPI client of the emulated instruments (no pyvisa).

:class:`RawClient` speaks the emulator's transport directly: newline-terminated
program messages and IEEE 488.2 definite-length blocks over TCP with Nagle
off. :func:`configure` and :func:`step` send what the ``awg-osc`` driver
sends, once per run and once per step, so that the emulator's tests and its
benchmark exercise it without pyvisa in between.
"""

from __future__ import annotations

import socket
import time

import numpy as np

#: AWG samples per step: one 240 ns input at 25 GS/s.
N_AWG = 6000
#: Scope samples per step: 240 ns at 50 GS/s.
N_SCOPE = 12000


class RawClient:
    """Minimal newline-terminated SCPI client over a plain TCP socket."""

    def __init__(self, resource: str, timeout_s: float = 5.0):
        _, host, port, _ = resource.split("::")
        self.sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = bytearray()

    def write(self, msg: str | bytes) -> None:
        """Send one program message (terminator added)."""
        data = msg.encode() if isinstance(msg, str) else msg
        self.sock.sendall(data + b"\n")

    def _fill(self, n: int) -> None:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("instrument closed the connection")
            self.buf += chunk

    def read_line(self) -> str:
        """One response line, terminator removed."""
        while True:
            i = self.buf.find(b"\n")
            if i >= 0:
                line = bytes(self.buf[:i])
                del self.buf[: i + 1]
                return line.decode("latin-1")
            self._fill(len(self.buf) + 1)

    def query(self, msg: str) -> str:
        """Write then read one line."""
        self.write(msg)
        return self.read_line()

    def query_block(self, msg: str) -> bytes:
        """Write then read an IEEE 488.2 definite-length block (and its terminator)."""
        self.write(msg)
        self._fill(2)
        if self.buf[0:1] != b"#":
            raise ValueError(f"not a block: {bytes(self.buf[:20])!r}")
        nd = int(self.buf[1:2])
        self._fill(2 + nd)
        length = int(self.buf[2 : 2 + nd])
        end = 2 + nd + length
        self._fill(end + 1)
        data = bytes(self.buf[2 + nd : end])
        del self.buf[: end + 1]
        return data

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


def float_block(values: np.ndarray) -> bytes:
    """float32 little-endian samples as an IEEE 488.2 block."""
    payload = np.asarray(values, dtype="<f4").tobytes()
    length = str(len(payload)).encode()
    return b"#" + str(len(length)).encode() + length + payload


def configure_commands(
    n_awg: int = N_AWG,
    n_scope: int = N_SCOPE,
    vpp: float = 0.3,
    ch1_scale_v: float = 0.03,
    ch1_offset_v: float = 0.14,
) -> tuple[list[str], list[str]]:
    """The awg-osc driver's configure-once sequence: AWG commands, scope commands.

    The AWG's marker data (marker 1 high for the first node) follows the AWG
    commands; each client sends it in its own block format.
    """
    awg = [
        "*CLS",
        "CLOCk:SRATe 25e9",
        f'WLISt:WAVeform:NEW "labrl_u",{n_awg}',
        'SOURce1:CASSet:WAVeform "labrl_u"',
        f"SOURce1:VOLTage:AMPLitude {vpp}",
        "SOURce1:RMODe TRIGgered",
        "SOURce1:TINPut ATRigger",
        "OUTPut1:STATe ON",
        "AWGControl:RUN",
    ]
    scope = [
        "*CLS",
        "HEADer OFF",
        "HORizontal:MODE MANual",
        "HORizontal:MODE:SAMPLERate 50e9",
        f"HORizontal:MODE:RECOrdlength {n_scope}",
        "HORizontal:POSition 0",
        f"CH1:SCAle {ch1_scale_v}",
        f"CH1:OFFSet {ch1_offset_v}",
        "CH2:SCAle 0.2",
        "TRIGger:A:EDGE:SOUrce CH2",
        "TRIGger:A:EDGE:SLOpe RISe",
        "TRIGger:A:LEVel:CH2 0.5",
        "ACQuire:MODe SAMple",
        "ACQuire:STOPAfter SEQuence",
        "DATa:SOUrce CH1",
        "DATa:ENCdg SRIbinary",
        "WFMOutpre:BYT_Nr 1",
        "DATa:STARt 1",
        f"DATa:STOP {n_scope}",
    ]
    return awg, scope


def first_node_marker(n_awg: int = N_AWG) -> np.ndarray:
    """Marker bytes: marker 1 (bit 6) high for the first node's 10 samples."""
    marker = np.zeros(n_awg, dtype=np.uint8)
    marker[:10] = 0x40
    return marker


def configure(awg: RawClient, scope: RawClient, n_awg: int = N_AWG, n_scope: int = N_SCOPE) -> None:
    """Send :func:`configure_commands` and the marker over raw sockets."""
    awg_cmds, scope_cmds = configure_commands(n_awg, n_scope)
    for cmd in awg_cmds:
        awg.write(cmd)
    marker = first_node_marker(n_awg)
    length = str(n_awg).encode()
    awg.write(
        f'WLISt:WAVeform:MARKer:DATA "labrl_u",0,{n_awg},'.encode()
        + b"#"
        + str(len(length)).encode()
        + length
        + marker.tobytes()
    )
    for cmd in scope_cmds:
        scope.write(cmd)
    awg.query("*OPC?")
    scope.query("*OPC?")


def step(awg: RawClient, scope: RawClient, u: np.ndarray) -> bytes:
    """One step: upload, arm, wait for READY, trigger, *OPC?, CURVe?; returns the codes."""
    awg.write(f'WLISt:WAVeform:DATA "labrl_u",0,{u.shape[0]},'.encode() + float_block(u))
    scope.write("ACQuire:STATE ON")
    deadline = time.monotonic() + 5.0
    while scope.query("TRIGger:STATE?") != "READY":
        if time.monotonic() > deadline:
            raise TimeoutError("scope did not become READY within 5 s")
    awg.write("TRIGger:SEQuence:IMMediate ATRigger")
    if scope.query("*OPC?") != "1":
        raise RuntimeError("unexpected *OPC? answer")
    return scope.query_block("CURVe?")
