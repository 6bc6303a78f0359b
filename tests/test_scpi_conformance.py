"""Every SCPI header the drivers send exists in Tektronix's own command trees.

The trees are tm_devices' (the ``test`` extra): ``AWG70KACommands`` for the
AWG70002A and ``DPO70KSXCommands`` for the DPO72304SX, walked once per
session. The headers are those the emulator logs (``command_log``) while the
drivers open, step one and several trials, run the bench checks of
``labrl doctor`` (also with swapped cables, which changes the trigger), read
an injected error and shut down.

A sent header matches a tree header when their mnemonics agree one by one
(each in its long or short form, case-insensitively, numeric suffixes
allowed where the tree has one), except for nodes the programmer manuals
mark optional (``[:LEVel]``...), which either side may leave out. A query
needs a queryable node, a command a settable one.
"""

from __future__ import annotations

import re

import pytest

pytest.importorskip("tm_devices", reason="tm-devices (the test extra) ships the command trees")

from tm_devices.commands.awg70ka_commands import AWG70KACommands  # noqa: E402
from tm_devices.commands.dpo70ksx_commands import DPO70KSXCommands  # noqa: E402
from tm_devices.commands.helpers.generic_commands import (  # noqa: E402
    BaseCmd,
    DefaultDictPassKeyToFactory,
)
from tm_devices.commands.helpers.scpi_commands import (  # noqa: E402
    SCPICmdRead,
    SCPICmdReadWithArguments,
    SCPICmdWrite,
    SCPICmdWriteNoArguments,
)

from drivers.doctor import Doctor  # noqa: E402
from labrl.recipe import validate_recipe  # noqa: E402
from sim_backend.emulator import (  # noqa: E402
    BenchFaults,
    EmulatorConfig,
    FaultConfig,
    running_emulator,
)
from tests.test_multiplex import inputs, make_backend  # noqa: E402

#: Headers with optional nodes ([brackets]) as the programmer manuals write them; a header
#: matching one, optional nodes given or not, conforms if the tree has a form of it.
OPTIONAL = {
    "awg": [
        "SOURce[n]:VOLTage[:LEVel][:IMMediate][:AMPLitude]",
        "SOURce[n]:VOLTage[:LEVel][:IMMediate]:OFFSet",
        "TRIGger[:SEQuence][:IMMediate]",
        "OUTPut[n][:STATe]",
        "SYSTem:ERRor[:NEXT]",
        "AWGControl:RUN[:IMMediate]",
        "AWGControl:STOP[:IMMediate]",
    ],
    "scope": [],
}

#: Headers the manuals document that tm_devices' tree lacks (asserted still absent below).
NOT_IN_TREE = {
    # SCPI-99's mandatory error queue, documented in the AWG70000 programmer manual;
    # tm_devices 3.7's AWG70KA tree has SYSTem:DATE/TIME/VERSion/SID only
    "awg": {"SYSTem:ERRor:NEXT?"},
    "scope": set(),
}

_SUFFIX = re.compile(r"^(.*?)(\d+)$")


def _mnemonic(text: str) -> tuple[str, str, bool]:
    """(long form, short form, has a numeric suffix) of a tree mnemonic, upper case."""
    m = _SUFFIX.match(text)
    base, suffix = (m.group(1), True) if m and not text.startswith("*") else (text, False)
    short = "".join(c for c in base if not c.islower())
    return base.upper(), short.upper(), suffix


def walk(root: object) -> dict[tuple[tuple[str, str, bool], ...], tuple[bool, bool]]:
    """Every node of a tm_devices command tree: mnemonics -> (queryable, settable)."""
    tree: dict[tuple[tuple[str, str, bool], ...], tuple[bool, bool]] = {}
    stack, seen = [root], set()
    while stack:
        node = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, BaseCmd):
            key = tuple(_mnemonic(t) for t in node._cmd_syntax.split(":"))
            q = isinstance(node, (SCPICmdRead, SCPICmdReadWithArguments))
            w = isinstance(node, (SCPICmdWrite, SCPICmdWriteNoArguments))
            old = tree.get(key, (False, False))
            tree[key] = (old[0] or q, old[1] or w)
        for value in vars(node).values():
            if isinstance(value, DefaultDictPassKeyToFactory):
                stack.append(value[1])  # SOURce1, CH1, ...: the suffix stands for any
            elif isinstance(value, BaseCmd):
                stack.append(value)
    return tree


@pytest.fixture(scope="module")
def trees():
    return {"awg": walk(AWG70KACommands()), "scope": walk(DPO70KSXCommands())}


def _token_matches(sent: str, node: tuple[str, str, bool]) -> bool:
    long, short, suffix = node
    m = _SUFFIX.match(sent)
    base, has_suffix = (m.group(1), True) if m and not sent.startswith("*") else (sent, False)
    return base.upper() in (long, short) and (suffix or not has_suffix)


def _pattern(syntax: str) -> list[tuple[tuple[str, str, bool], bool]]:
    """A manual's header syntax -> [(mnemonic forms, optional)], ``[n]`` a numeric suffix."""
    out = []
    for token in syntax.replace("[:", ":[").split(":"):
        optional = token.startswith("[") and token.endswith("]") and not token.endswith("[n]")
        token = token[1:-1] if optional else token
        suffix = token.endswith("[n]")
        long, short, _ = _mnemonic(token.removesuffix("[n]"))
        out.append(((long, short, suffix), optional))
    return out


def _matches(sent: list, pattern: list) -> bool:
    """Whole-header match of tokens (strings, or tree mnemonics) against a pattern."""
    if not pattern:
        return not sent
    node, optional = pattern[0]
    if optional and _matches(sent, pattern[1:]):
        return True
    return bool(sent) and _same(sent[0], node) and _matches(sent[1:], pattern[1:])


def _same(token: str | tuple[str, str, bool], node: tuple[str, str, bool]) -> bool:
    if isinstance(token, tuple):  # a tree mnemonic
        return token[0] == node[0] and (node[2] or not token[2])
    return _token_matches(token, node)


def conforms(header: str, tree: dict, optional: list[str]) -> bool:
    query = header.endswith("?")
    tokens = header.rstrip("?").lstrip(":").split(":")
    usable = [node for node, (q, w) in tree.items() if (q if query else w)]
    exact = [[(n, False) for n in node] for node in usable]
    if any(_matches(tokens, pattern) for pattern in exact):
        return True
    for syntax in optional:  # the manual allows leaving out nodes: any form in the tree
        pattern = _pattern(syntax)
        if _matches(tokens, pattern) and any(_matches(list(n), pattern) for n in usable):
            return True
    return False


def headers(command_log: list[str]) -> set[str]:
    """Program headers (with ``?`` for queries) of every logged message unit."""
    out = set()
    for message in command_log:
        if message.startswith("<"):
            continue
        for unit in message.split(";"):
            head = unit.strip().split(" ", 1)[0]
            if head:
                out.add(head)
    return out


def recipe_for(emu, **section):
    awg_osc = {
        "awg": {"resource": emu.awg_resource},
        "scope": {"resource": emu.scope_resource},
        "max_trials": 4,
        **section,
    }
    return validate_recipe(
        {"name": "conformance", "backend": {"kind": "awg-osc", "awg_osc": awg_osc}}, "<test>"
    )


@pytest.fixture(scope="module")
def sent() -> dict[str, set[str]]:
    """The headers the drivers send over a session that uses every driver path."""
    logs = {"awg": [], "scope": []}
    with running_emulator(EmulatorConfig(seed=0)) as emu:
        Doctor(recipe_for(emu), echo=lambda line: None).run()
        with make_backend(emu) as backend:
            backend.respond_batch(inputs(backend, 3))
            emu.scope.faults = FaultConfig(inject_error=(-300, "Device-specific error; test"))
            with pytest.raises(Exception, match="test"):
                backend.respond(inputs(backend, 1)[0])  # *ESR? then ALLEv?
        logs["awg"] += emu.awg.command_log
        logs["scope"] += emu.scope.command_log
    with running_emulator(EmulatorConfig(bench_faults=BenchFaults(swapped_channels=True))) as emu:
        Doctor(recipe_for(emu), echo=lambda line: None).run()
        logs["awg"] += emu.awg.command_log
        logs["scope"] += emu.scope.command_log
    return {k: headers(v) for k, v in logs.items()}


def test_the_session_used_the_driver_paths(sent):
    assert {"WLISt:WAVeform:DATA", "TRIGger:SEQuence:IMMediate", "OUTPut1:STATe?"} <= sent["awg"]
    assert {"WLISt:WAVeform:LMAXimum?", "SOURce1:VOLTage:AMPLitude"} <= sent["awg"]
    assert {"CURVe?", "ALLEv?", "TRIGger:A:EDGE:SOUrce", "HORizontal:MODE:RECOrdlength?"} <= sent[
        "scope"
    ]


@pytest.mark.parametrize("instrument", ["awg", "scope"])
def test_every_header_sent_is_in_the_command_tree(instrument, sent, trees):
    tree, optional = trees[instrument], OPTIONAL[instrument]
    missing = sorted(
        h
        for h in sent[instrument]
        if h not in NOT_IN_TREE[instrument] and not conforms(h, tree, optional)
    )
    assert missing == [], f"not in tm_devices' {instrument} tree: {missing}"


@pytest.mark.parametrize("instrument", ["awg", "scope"])
def test_the_exceptions_are_sent_and_still_missing_from_the_tree(instrument, sent, trees):
    for header in NOT_IN_TREE[instrument]:
        assert header in sent[instrument]
        assert not conforms(header, trees[instrument], OPTIONAL[instrument])


def test_the_matcher_rejects_what_the_instruments_would(trees):
    awg, scope = trees["awg"], trees["scope"]
    opt = OPTIONAL["awg"]
    assert conforms("SOURce1:VOLTage:AMPLitude", awg, opt)  # LEVel, IMMediate omitted
    assert conforms("SOUR2:VOLT:LEV:IMM:AMPL?", awg, opt)
    assert conforms("TRIGger:SEQuence:IMMediate", awg, opt)  # SEQuence given, the tree omits it
    assert not conforms("SOURce1:VOLTage:AMPLitud", awg, opt)  # neither long nor short
    assert not conforms("SOURce1:VOLTage:AMPLitude:OFFSet", awg, opt)
    assert not conforms("WLISt:WAVeform:LMAXimum", awg, opt)  # a query only
    assert not conforms("CURVe:DATA?", scope, OPTIONAL["scope"])
    assert conforms("CH3:SCAle", scope, OPTIONAL["scope"])
    assert not conforms("CH3:SCAle:LEVel", scope, OPTIONAL["scope"])  # no optional nodes there
