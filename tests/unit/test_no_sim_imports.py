"""Production code never needs ``sim/`` (docs/architecture.md): every module of capture,
sync, fitting, inference and avrig imports in a fresh interpreter whose import system refuses
``sim`` (a meta-path hook), and the only ``sim`` imports in production source are lazy ones
in the CLI's wiring of the sim backend."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("capture", "sync", "fitting", "inference", "avrig")

# Where production source may import sim: lazily (inside a function), in the CLI's wiring of
# the sim backend. (file, function) -> why.
ALLOWED = {
    ("avrig/pipelines.py", "open_backend"): "the sim branch of the backend factory",
    ("avrig/pipelines.py", "sim_backend"): "builds the sim Backend",
    ("avrig/commands/sim.py", "run"): "`avrig sim`: the simulator's own command",
    ("avrig/commands/enroll.py", "record_take"): "its --backend sim branch",
    ("avrig/commands/enroll.py", "sim_script"): "the protocol as the sim's script data",
    ("avrig/demo_budget.py", "_frame_s"): "the demo runs on the sim: it times the sim's renderer",
}

_BLOCKER = """
import importlib, importlib.abc, json, sys, traceback
class NoSim(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "sim" or name.startswith("sim."):
            raise ImportError(f"production code imported {name!r}")
        return None
sys.meta_path.insert(0, NoSim())
failed = {}
for mod in json.loads(sys.argv[1]):
    try:
        importlib.import_module(mod)
    except BaseException:
        failed[mod] = traceback.format_exc(limit=3)
print(json.dumps({"failed": failed, "sim_loaded": sorted(m for m in sys.modules
                                                         if m == "sim" or m.startswith("sim."))}))
"""


def _modules(package: str) -> list[str]:
    out = []
    for p in sorted((ROOT / package).rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts[-1] == "__main__":
            continue  # runs the CLI when imported
        out.append(".".join(parts))
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_every_production_module_imports_without_sim(package: str) -> None:
    mods = _modules(package)
    assert len(mods) >= 3, mods
    env = dict(os.environ, PYTHONPATH=str(ROOT), DEPTHAI_TELEMETRY="0",
               RAY_USAGE_STATS_ENABLED="0")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", _BLOCKER, json.dumps(mods)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["failed"] == {}, "\n".join(f"{m}:\n{tb}" for m, tb in res["failed"].items())
    assert res["sim_loaded"] == []


def test_the_hook_refuses_sim() -> None:
    # the check can fail: the simulator's own modules do not import under the hook
    env = dict(os.environ, PYTHONPATH=str(ROOT), DEPTHAI_TELEMETRY="0")
    r = subprocess.run([sys.executable, "-c", _BLOCKER, json.dumps(["sim.config", "fitting.arkit"])],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert list(res["failed"]) == ["sim.config"] and "imported 'sim'" in res["failed"]["sim.config"]


def _sim_imports(path: Path) -> list[tuple[str | None, int, bool]]:
    """(enclosing function or None at module level, line, inside an ``if``) per sim import."""
    tree = ast.parse(path.read_text())
    found: list[tuple[str | None, int, bool]] = []

    def visit(node: ast.AST, func: str | None, in_if: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                visit(child, child.name if func is None else func, False)
                continue
            names: list[str] = []
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                names = [child.module]
            if any(n == "sim" or n.startswith("sim.") for n in names):
                found.append((func, child.lineno, in_if))
            visit(child, func, in_if or isinstance(child, ast.If))

    visit(tree, None, False)
    return found


def test_sim_is_imported_only_lazily_where_the_cli_wires_the_sim() -> None:
    bad = []
    for package in PACKAGES:
        for p in sorted((ROOT / package).rglob("*.py")):
            rel = str(p.relative_to(ROOT))
            for func, line, _in_if in _sim_imports(p):
                if func is None or (rel, func) not in ALLOWED:
                    bad.append(f"{rel}:{line} (in {func or 'module level'})")
    assert bad == [], "production code imports sim: " + ", ".join(bad)


def test_the_backend_factory_imports_sim_only_in_its_sim_branch() -> None:
    for func, line, in_if in _sim_imports(ROOT / "avrig/pipelines.py"):
        assert func == "sim_backend" or in_if, f"avrig/pipelines.py:{line}"


def test_enrolling_from_an_oak_does_not_import_sim() -> None:
    # `avrig enroll` reads its protocol from fitting.enrollment; the sim is reached only in
    # its --backend sim branch (directly, or through sim_script called there)
    path = ROOT / "avrig/commands/enroll.py"
    for func, line, in_if in _sim_imports(path):
        assert func in ("record_take", "sim_script") and (in_if or func == "sim_script"), line
    tree = ast.parse(path.read_text())
    run = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "record_take")
    calls_in_if = {
        id(c)
        for node in ast.walk(run)
        if isinstance(node, ast.If)
        for c in ast.walk(node)
        if isinstance(c, ast.Call)
    }
    calls = [c for c in ast.walk(run) if isinstance(c, ast.Call)
             and isinstance(c.func, ast.Name) and c.func.id == "sim_script"]  # fmt: skip
    assert calls and all(id(c) in calls_in_if for c in calls)
