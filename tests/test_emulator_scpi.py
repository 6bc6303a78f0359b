"""Parser and transport of the instrument emulator: SCPI rules, blocks, error queue."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from sim_backend.emulator import EmulatorConfig
from sim_backend.emulator.raw_client import RawClient, float_block
from sim_backend.emulator.scpi import (
    CommandTree,
    ScpiError,
    frame_message,
    nr3,
    parse_number,
    split_units,
)
from tests.conftest import open_visa

# ---------------------------------------------------------------- pure functions


def test_frame_skips_block_payload_with_newlines_and_semicolons():
    payload = b"\n;\n;ab"
    msg = b'WLIS:WAV:DATA "x",0,#16' + payload + b"\nNEXT\n"
    fr = frame_message(msg)
    assert msg[: fr.end].endswith(payload)
    assert msg[fr.end + 1 :] == b"NEXT\n"


def test_frame_reports_incomplete_block_end():
    msg = b'DATA "x",#3100' + b"\n" * 10
    fr = frame_message(msg)
    assert fr.end is None
    assert fr.block_end == len(b'DATA "x",#3100') + 100


def test_frame_skips_quoted_hash_and_newline_ends_unterminated_string():
    assert frame_message(b'WLIS:WAV:NEW "a#9",10\n').end == 21
    assert frame_message(b'WLIS:WAV:NEW "abc\nX').end == 17


def test_split_units_compound_strings_and_blocks():
    units = split_units(b"a:b 1, 2 ;*IDN?;c 'it''s',#13x;y")
    assert [(u.header, u.query) for u in units] == [("a:b", False), ("*IDN", True), ("c", False)]
    assert [p.value for p in units[0].params] == ["1", "2"]
    assert units[2].params[0].value == "it's"
    assert units[2].params[1].value == b"x;y"


def test_split_units_marks_malformed_block():
    (unit,) = split_units(b"DATA #x12")
    assert unit.error is not None and unit.error.code == -161


@pytest.mark.parametrize(
    ("text", "unit", "value"),
    [
        ("25E9", "HZ", 25e9),
        ("12.5GHZ", "HZ", 12.5e9),
        ("3MHZ", "HZ", 3e6),
        ("300mV", "V", 0.3),
        ("+.5", None, 0.5),
        ("-1", None, -1.0),
        ("12ns", "S", 12e-9),
        ("#H1F", None, 31.0),
        ("#B101", None, 5.0),
    ],
)
def test_parse_number_nr1_nr2_nr3_and_suffixes(text, unit, value):
    assert parse_number(text, unit) == pytest.approx(value)


@pytest.mark.parametrize(
    ("text", "code"), [("abc", -104), ("3 furlongs", -131), ("1.2.3", -104), ("3XV", -131)]
)
def test_parse_number_errors(text, code):
    with pytest.raises(ScpiError) as e:
        parse_number(text, "V")
    assert e.value.code == code


def test_tree_short_long_optional_and_suffix():
    tree = CommandTree()
    tree.add("SOURce[n]:VOLTage[:LEVel][:IMMediate][:AMPLitude]", set=lambda r: None)
    tree.add("CH<x>:SCAle", set=lambda r: None)
    for header in ("SOUR2:VOLT", "SOURCE2:VOLTAGE:LEVEL:IMM:AMPL", "SOUR2:VOLT:AMPL"):
        cmd, suffixes, _ = tree.lookup(tuple(header.split(":")))
        assert suffixes[0] == 2, header
    assert tree.lookup(("SOUR", "VOLT"))[1][0] == 1  # optional suffix defaults to 1
    assert tree.lookup(("SOURC", "VOLT")) is None  # neither short nor long form
    assert tree.lookup(("CH3", "SCA"))[1] == (3,)
    assert tree.lookup(("CH", "SCA")) is None  # required suffix


def test_nr3_format():
    assert nr3(0.1) == "100.0000E-3"
    assert nr3(20e-12) == "20.0000E-12"
    assert nr3(0.0) == "0.0E+0"


# ---------------------------------------------------------------- over TCP


@pytest.fixture
def emulator_config():
    """conftest's ``emu`` with a short block timeout, so that truncated blocks fail fast."""
    return EmulatorConfig(seed=1, block_timeout_s=0.2)


def test_long_short_and_mixed_case_forms_agree(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    awg.write("clock:srate 12.5e9")
    answers = {awg.query(q) for q in ("CLOCk:SRATe?", "CLOC:SRAT?", "clock:srat?", "ClOcK:sRaTe?")}
    assert answers == {"1.2500000000E+10"}
    assert awg.query("SYST:ERR?") == '0,"No error"'
    awg.write("CLOCKS:SRATE?")  # neither form: undefined header, no answer
    awg.write("CLO:SRAT 1e9")  # an abbreviation between short and long is not SCPI
    assert awg.query("SYSTem:ERRor:NEXT?").startswith("-113,")
    assert awg.query("SYST:ERR?").startswith("-113,")
    assert awg.query("CLOC:SRAT?") == "1.2500000000E+10"


def test_compound_messages_and_path_rule(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    assert awg.query("SOUR1:VOLT 0.4;VOLT?") == "4.0000000000E-01"
    assert awg.query("*IDN?;:AWGC:RST?") == "TEKTRONIX,AWG70002A,B030597,FV:7.1.0170.0;0"
    # relative to SOURce1: there is no SOURce1:AWGControl, so this is -113
    awg.write("SOUR1:VOLT 0.3;AWGC:RST?")
    assert awg.query("SYST:ERR?").startswith("-113,")


def test_query_with_nothing_to_answer_leaves_nothing(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    assert awg.query("CLOC:SRAT?;FOO?;*IDN?") == (
        "2.5000000000E+10;TEKTRONIX,AWG70002A,B030597,FV:7.1.0170.0"
    )
    scope = open_visa(rm, emu.scope_resource)
    scope.write("FOO:BAR?")
    scope.write("CURVe?")  # no record yet: an execution error, no block
    assert scope.query("*IDN?").startswith("TEKTRONIX,DPO72304SX,")


def test_values_out_of_range_are_errors_not_clamps(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    awg.write("SOUR1:VOLT 0.3")
    awg.write("SOUR1:VOLT 0.6")
    assert awg.query("SYST:ERR?").startswith("-222,")
    assert awg.query("SOUR1:VOLT?") == "3.0000000000E-01"
    awg.write("CLOC:SRAT 26e9")
    assert awg.query("SYST:ERR?").startswith("-222,")
    assert awg.query("CLOC:SRAT?") == "2.5000000000E+10"
    scope = open_visa(rm, emu.scope_resource)
    scope.write("HEADer OFF;CH1:SCAle 5")
    assert scope.query("*ESR?") == str(16 + 128)  # EXE, and PON since power-on
    assert "-222" in scope.query("ALLEv?")
    assert scope.query("CH1:SCA?") == "100.0000E-3"


def test_block_with_newline_and_semicolon_is_intact(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    awg.write('WLIS:WAV:NEW "w",8')
    value = np.frombuffer(b"\n;\n;", dtype="<f4")[0]  # 2.1e-3: its bytes are \n ; \n ;
    data = np.full(8, value, dtype="<f4")
    awg.write_raw(b'WLIS:WAV:DATA "w",0,8,' + float_block(data) + b"\n")
    assert awg.query("SYST:ERR?") == '0,"No error"'
    back = awg.query_binary_values('WLIS:WAV:DATA? "w"', datatype="f", container=np.array)
    np.testing.assert_array_equal(back, data)
    assert emu.awg.command_log[1] == 'WLIS:WAV:DATA "w",0,8,#<8 float32>'


def test_truncated_block_is_an_error_not_a_hang(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    awg.write('WLIS:WAV:NEW "w",100')
    awg.write_raw(b'WLIS:WAV:DATA "w",0,100,#3400' + b"\x00" * 100 + b"\n")
    time.sleep(0.5)  # > block_timeout_s: the server gives up on the missing 300 bytes
    t0 = time.monotonic()
    assert awg.query("SYST:ERR?").startswith("-161,")
    assert time.monotonic() - t0 < 0.5
    assert awg.query("*IDN?").startswith("TEKTRONIX,AWG70002A")


def test_malformed_block_header_is_an_error(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    awg.write('WLIS:WAV:NEW "w",4')
    awg.write('WLIS:WAV:DATA "w",0,4,#x1234')
    assert awg.query("SYST:ERR?").startswith("-161,")
    awg.write('WLIS:WAV:DATA "w",0,4,#18abcdefgh')  # 8 bytes but size 4 samples
    assert awg.query("SYST:ERR?").startswith("-161,")


def test_unknown_header_queues_113_and_connection_stays_usable(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    awg.write("FOO:BAR 1")
    assert awg.query("*ESR?") == str(32 + 128)  # CME (+ PON from power-on)
    assert awg.query("SYST:ERR?").startswith('-113,"Undefined header')
    assert awg.query("SYST:ERR?") == '0,"No error"'
    scope = open_visa(rm, emu.scope_resource)
    scope.write("*CLS;FOO")
    assert scope.query("ALLEv?") == ':ALLEV 1,"No events to report - new events pending *ESR?"'
    scope.write("HEADer OFF")
    assert scope.query("*ESR?") == "32"
    assert scope.query("ALLEv?").startswith('-113,"Undefined header')
    assert scope.query("EVMsg?") == '0,"No events to report - queue empty"'
    assert scope.query("HEADer?") == "0"


def test_error_queue_overflow_ends_in_350(emu, rm):
    awg = open_visa(rm, emu.awg_resource)
    for _ in range(40):
        awg.write("BOGUS")
    codes = [int(awg.query("SYST:ERR?").split(",")[0]) for _ in range(33)]
    assert codes[:31] == [-113] * 31 and codes[31] == -350 and codes[32] == 0


def test_header_on_prefixes_scope_answers(emu, rm):
    scope = open_visa(rm, emu.scope_resource)
    assert scope.query("CH1:SCA?") == ":CH1:SCALE 100.0000E-3"
    assert scope.query("*IDN?").startswith("TEKTRONIX")  # common queries carry no header
    scope.write("VERBose OFF")
    assert scope.query("CH1:SCALE?") == ":CH1:SCA 100.0000E-3"


def test_raw_socket_client_gets_the_same_answers(emu, rm):
    queries_awg = ["*IDN?", "CLOC:SRAT?", "SOUR1:RMOD?", "AWGC:RST?", "SYST:ERR?", "WLIS:SIZE?"]
    queries_scope = ["*IDN?", "HEADer OFF;CH1:SCA?", "WFMOutpre?", "DAT:ENC?", "TRIG:STATE?"]
    visa_awg, visa_scope = open_visa(rm, emu.awg_resource), open_visa(rm, emu.scope_resource)
    a = [visa_awg.query(q) for q in queries_awg]
    s = [visa_scope.query(q) for q in queries_scope]
    raw_awg, raw_scope = RawClient(emu.awg_resource), RawClient(emu.scope_resource)
    try:
        assert [raw_awg.query(q) for q in queries_awg] == a
        assert [raw_scope.query(q) for q in queries_scope] == s
    finally:
        raw_awg.close()
        raw_scope.close()


def test_sockets_have_nodelay_and_serve_clients_in_turn(emu):
    for _ in range(3):
        c = RawClient(emu.awg_resource)
        assert c.query("*IDN?").startswith("TEKTRONIX")
        c.close()
    c = RawClient(emu.awg_resource)
    peer = c.sock.getsockname()
    assert peer[0] == "127.0.0.1"
    c.close()
    # the server side: accepted sockets carry TCP_NODELAY (read back from the live socket)
    c = RawClient(emu.scope_resource)
    c.query("*IDN?")
    socks = list(emu.scope._conns)
    assert socks and all(s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) for s in socks)
    c.close()


def test_lex_error_before_a_block_skips_the_whole_block():
    units = split_units(b'DATA "w" 0,#14;;;;;*IDN?')
    assert [u.header for u in units] == ["DATA", "*IDN"]
    assert units[0].error.code == -103 and units[1].error is None
