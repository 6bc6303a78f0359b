"""What a sweep worker loads: never the CLI, and for a ``sim`` trial never pyvisa or drivers."""

from __future__ import annotations

import ast
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from labrl.sweep import plan_sweep
from tests.conftest import ROOT

SWEEP_DIR = ROOT / "labrl" / "sweep"


def imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, at the top or inside functions."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_no_module_of_the_sweep_imports_the_cli_drivers_or_backends():
    files = sorted(SWEEP_DIR.glob("*.py"))
    assert {p.name for p in files} >= {"grid.py", "plan.py", "trial.py", "orchestrate.py"}
    for path in files:
        bad = {
            m
            for m in imported_modules(path)
            if m == "labrl.cli" or m.startswith(("labrl.cli.", "drivers", "sim_backend", "pyvisa"))
        }
        assert not bad, f"{path.name} imports {sorted(bad)}"
    assert not (ROOT / "labrl" / "sweep.py").exists()  # no second copy beside the package


#: Runs the trial given as JSON in a fresh interpreter, as a worker unpickling it would.
WORKER = """
import json, sys
from labrl.sweep.plan import TrialSpec
from labrl.sweep.trial import run_trial
row = run_trial(TrialSpec(**json.loads(sys.argv[1])))
loaded = sorted(m for m in sys.modules if m.split(".")[0] in {"pyvisa", "pyvisa_py", "drivers"})
print(json.dumps({"status": row["status"], "message": row.get("message"), "loaded": loaded,
                  "cli": "labrl.cli" in sys.modules, "dask": "distributed" in sys.modules}))
"""


def test_a_sim_trial_in_a_fresh_process_loads_neither_pyvisa_nor_drivers(tmp_path):
    plan = plan_sweep(
        None, [], tmp_path / "s", trials=1, episodes=2, sets=["run.state_interval_s=0"]
    )
    spec = json.dumps(dataclasses.asdict(plan.trials[0]))
    res = subprocess.run(
        [sys.executable, "-c", WORKER, spec], capture_output=True, text=True, timeout=180, cwd=ROOT
    )
    assert res.returncode == 0, res.stderr
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    assert seen["status"] == "completed", seen["message"]
    assert seen["loaded"] == [] and not seen["cli"] and not seen["dask"]
    assert (Path(plan.trials[0].run_dir) / "rewards.png").is_file()
