"""The packages' layering (docs/architecture.md): which package may import which.

morph_core is shared by all and imports none of them; the plant knows only morph_core; the autopilot
never imports the plant nor the ground tools (it must fly a plant it knows only through the sim link);
the ground-station client speaks MAVLink with morph_core's codecs and never imports the autopilot.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("morph_core", "sitl_plant", "autopilot", "gcs_tools")


def imported(path: Path) -> set[str]:
    """The top-level packages of this project a file imports (absolute imports; relative ones stay inside)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = (
            [a.name for a in node.names]
            if isinstance(node, ast.Import)
            else ([node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
        )
        found |= {n.split(".")[0] for n in names if n.split(".")[0] in PACKAGES}
    return found


RULES = [  # (files, packages they must not import)
    ("morph_core", {"sitl_plant", "autopilot", "gcs_tools"}),
    ("sitl_plant", {"autopilot", "gcs_tools"}),
    ("autopilot", {"sitl_plant", "gcs_tools"}),
    ("gcs_tools/client/gcs_client.py", {"autopilot"}),
    ("gcs_tools/client/fly.py", {"autopilot"}),
    ("gcs_tools/client/missionfile.py", {"autopilot"}),
]


@pytest.mark.parametrize("where, forbidden", RULES, ids=[r[0] for r in RULES])
def test_a_package_imports_only_what_is_below_it(where, forbidden):
    target = ROOT / where
    files = [target] if target.is_file() else sorted(target.rglob("*.py"))
    assert files
    wrong = {str(p.relative_to(ROOT)): sorted(imported(p) & forbidden) for p in files if imported(p) & forbidden}
    assert wrong == {}


def test_the_scan_sees_an_import():
    probe = ROOT / "gcs_tools" / "sitl" / "stack.py"
    assert "autopilot" in imported(probe)  # the launcher resolves controller specs through the registry
