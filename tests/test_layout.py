"""Layout rules of the repository, read from the source (AST, nothing is imported).

- ``drivers/`` works unchanged on real instruments: it imports nothing from ``sim_backend``;
- the emulator (``sim_backend/emulator/``) impersonates instruments and never knows their
  drivers: it imports nothing from ``drivers``;
- ``labrl/`` is the core: it imports neither ``drivers``, ``sim_backend`` nor ``benchmarks``
  (entry points resolve them);
- no module under ``labrl/`` is over 500 lines;
- no module switches matplotlib's backend when imported (``matplotlib.use`` at module level);
- nothing pickles: no import of ``pickle`` or of a module that unpickles, no
  ``allow_pickle`` other than False.

Every ``import`` counts, also one inside a function.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_CORE_LINES = 500
#: Modules whose loading runs pickle, and so code from the data.
PICKLE_MODULES = {"pickle", "_pickle", "cPickle", "cloudpickle", "dill", "shelve"}
_SKIP_DIRS = {"build", "dist", "__pycache__"}


@cache
def project_files() -> tuple[Path, ...]:
    """Every Python file of the repository, virtual environments and build output left out."""
    return tuple(
        sorted(
            p
            for p in ROOT.rglob("*.py")
            if not any(
                d.startswith(".") or d in _SKIP_DIRS or d.endswith(".egg-info")
                for d in p.relative_to(ROOT).parts[:-1]
            )
        )
    )


def files_under(folder: str) -> list[Path]:
    top = ROOT / folder
    return [p for p in project_files() if p.is_relative_to(top)]


@cache
def parsed(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def where(path: Path, line: int) -> str:
    return f"{path.relative_to(ROOT)}:{line}"


# -- the checks, on one parsed module ----------------------------------------------------


def imported_modules(module: ast.Module, package: str) -> list[tuple[int, str]]:
    """(line, absolute name) of every import; ``package`` resolves relative ones."""
    parts = package.split(".") if package else []
    out = []
    for node in ast.walk(module):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = parts[: len(parts) - node.level + 1] if node.level else []
            name = ".".join([*base, *([node.module] if node.module else [])])
            out.append((node.lineno, name))
            if node.module is None:  # from . import x: x may be a module of the package
                out += [(node.lineno, f"{name}.{a.name}") for a in node.names]
    return out


def _calls_at_import(node: ast.AST):
    """Calls that run when the module is imported: not inside a function or a lambda."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            continue
        if isinstance(child, ast.Call):
            yield child
        yield from _calls_at_import(child)


def matplotlib_use_at_import(module: ast.Module) -> list[int]:
    """Lines of ``matplotlib.use(...)`` (under any alias) run at import."""
    modules, functions = set(), set()
    for node in ast.walk(module):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "matplotlib" or (a.name.startswith("matplotlib.") and not a.asname):
                    modules.add(a.asname or "matplotlib")
        elif isinstance(node, ast.ImportFrom) and node.module == "matplotlib":
            functions |= {a.asname or a.name for a in node.names if a.name == "use"}
    lines = []
    for call in _calls_at_import(module):
        f = call.func
        if (
            isinstance(f, ast.Attribute)
            and f.attr == "use"
            and isinstance(f.value, ast.Name)
            and f.value.id in modules
        ) or (isinstance(f, ast.Name) and f.id in functions):
            lines.append(call.lineno)
    return lines


def pickle_uses(module: ast.Module) -> list[tuple[int, str]]:
    """(line, what) of every import of a pickling module and every ``allow_pickle`` not False."""
    found = [
        (line, f"imports {name}")
        for line, name in imported_modules(module, "")
        if name.split(".")[0] in PICKLE_MODULES
    ]
    for node in ast.walk(module):
        if (
            isinstance(node, ast.keyword)
            and node.arg == "allow_pickle"
            and not (isinstance(node.value, ast.Constant) and node.value.value is False)
        ):
            found.append((node.value.lineno, "allow_pickle not False"))
    return found


def package_of(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1])


# -- the checks see what they should ------------------------------------------------------


def test_imports_are_found_anywhere_and_relative_ones_resolved():
    src = (
        "import os.path\n"
        "from . import awg\n"
        "from ..optics import OpticalChain\n"
        "def f():\n"
        "    from drivers.scpi import ScpiInstrument\n"
    )
    names = [n for _, n in imported_modules(ast.parse(src), "sim_backend.emulator")]
    assert names == [
        "os.path",
        "sim_backend.emulator",
        "sim_backend.emulator.awg",
        "sim_backend.optics",
        "drivers.scpi",
    ]


def test_matplotlib_use_is_found_at_import_only():
    at_import = (
        "import matplotlib as mpl\n"
        "from matplotlib import use as switch\n"
        "mpl.use('Agg')\n"
        "if True:\n"
        "    switch('Agg')\n"
        "class A:\n"
        "    mpl.use('Agg')\n"
    )
    assert matplotlib_use_at_import(ast.parse(at_import)) == [3, 5, 7]
    inside = "import matplotlib\ndef plot():\n    matplotlib.use('Agg')\n"
    assert matplotlib_use_at_import(ast.parse(inside)) == []
    via_pyplot = "import matplotlib.pyplot\nmatplotlib.use('x')\n"
    assert matplotlib_use_at_import(ast.parse(via_pyplot)) == [2]


def test_pickle_uses_are_found():
    src = (
        "import pickle as p\n"
        "def load(f):\n"
        "    from cloudpickle import loads\n"
        "    np.load(f, allow_pickle=True)\n"
        "    np.load(f, allow_pickle=False)\n"
    )
    assert pickle_uses(ast.parse(src)) == [
        (1, "imports pickle"),
        (3, "imports cloudpickle"),
        (4, "allow_pickle not False"),
    ]


def test_the_scan_sees_every_package():
    for folder in ("labrl", "drivers", "sim_backend/emulator", "benchmarks", "tests"):
        assert files_under(folder), folder
    assert Path(__file__).resolve() in project_files()
    assert not any(".venv" in p.parts for p in project_files())


# -- the rules, on the repository -----------------------------------------------------------


@pytest.mark.parametrize(
    ("folder", "packages"),
    [
        ("drivers", {"sim_backend"}),
        ("sim_backend/emulator", {"drivers"}),
        ("labrl", {"drivers", "sim_backend", "benchmarks"}),
    ],
)
def test_dependency_direction(folder, packages):
    found = [
        f"{where(path, line)}: imports {name}"
        for path in files_under(folder)
        for line, name in imported_modules(parsed(path), package_of(path))
        if name.split(".")[0] in packages
    ]
    assert not found, "\n".join(found)


def test_core_modules_stay_short():
    found = [
        f"{path.relative_to(ROOT)}: {n} lines"
        for path in files_under("labrl")
        if (n := len(path.read_text().splitlines())) > MAX_CORE_LINES
    ]
    assert not found, "\n".join(found)


def test_no_matplotlib_backend_switch_at_import():
    found = [
        f"{where(path, line)}: matplotlib.use at import"
        for path in project_files()
        for line in matplotlib_use_at_import(parsed(path))
    ]
    assert not found, "\n".join(found)


#: Tests that write hostile pickled files on purpose, to show they are refused unopened;
#: they may pass allow_pickle=True to numpy's writers, never import pickle.
WRITES_HOSTILE_FILES = {"tests/test_state_format.py"}


def test_nothing_pickles():
    found = [
        f"{where(path, line)}: {what}"
        for path in project_files()
        for line, what in pickle_uses(parsed(path))
        if not (
            what == "allow_pickle not False"
            and path.relative_to(ROOT).as_posix() in WRITES_HOSTILE_FILES
        )
    ]
    assert not found, "\n".join(found)
