"""The simulator is an independent witness: ``sim/`` imports nothing from ``fitting/`` except
the 52 names (``fitting.arkit``) and pure geometry (``fitting.geometry``) — never the rig
the labeller fits (ARCHITECTURE.md, the layout table)."""

from __future__ import annotations

import ast
from pathlib import Path

SIM = Path(__file__).resolve().parents[2] / "sim"
ALLOWED_FROM_FITTING = {"fitting.arkit", "fitting.geometry"}


def fitting_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of ``fitting`` or a submodule in a file, at any depth
    (a lazy import inside a function counts as much as one at the top)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # "from fitting import rig" imports fitting.rig
            if node.module == "fitting":
                names = [f"fitting.{a.name}" for a in node.names]
            else:
                names = [node.module]
        else:
            continue
        found += [(node.lineno, n) for n in names if n == "fitting" or n.startswith("fitting.")]
    return found


def test_sim_imports_only_the_names_and_geometry_from_fitting() -> None:
    files = sorted(SIM.rglob("*.py"))
    assert len(files) > 10 and any(f.parent.name == "face" for f in files)
    bad = [
        f"{f.relative_to(SIM.parent)}:{line}: {mod}"
        for f in files
        for line, mod in fitting_imports(f)
        if mod not in ALLOWED_FROM_FITTING
    ]
    assert not bad, "sim/ must not import the labeller's rig or solver:\n" + "\n".join(bad)


def test_the_rule_sees_every_import_form(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text(
        "import fitting.rig\n"
        "from fitting import rig_mesh\n"
        "from fitting.arkit import INDEX\n"
        "def f():\n    from fitting.personalize import personalize\n"
        "from . import local\n"
        "import numpy\n"
    )
    got = [m for _, m in fitting_imports(src)]
    assert got == ["fitting.rig", "fitting.rig_mesh", "fitting.arkit", "fitting.personalize"]
