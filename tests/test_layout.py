"""The layout by role (docs/architecture.md, "Map"): the controller package is the real-time
process and loads numpy alone, never scipy, matplotlib, torch, the server or the research
package; the server never imports the command line. Checked on the source and, module by
module, in a fresh interpreter (an import made inside a function counts too)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONTROLLER_FORBIDDEN = (
    "scipy",
    "matplotlib",
    "torch",
    "server",
    "analysis",
    "pandas",
    "sklearn",
    "ray",
)
SERVER_FORBIDDEN = ("phrilab", "benchmarks")
"""The server is a library the command line starts; it never reaches back into the CLI."""


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _modules(package: str) -> list[str]:
    return [
        ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for p in sorted((ROOT / package).rglob("*.py"))
    ]


@pytest.mark.parametrize(
    ("package", "forbidden"), [("controller", CONTROLLER_FORBIDDEN), ("server", SERVER_FORBIDDEN)]
)
def test_no_module_imports_what_its_role_forbids(package: str, forbidden: tuple[str, ...]) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert len(files) > 10
    bad = {
        str(f.relative_to(ROOT)): sorted(_imports(f) & set(forbidden))
        for f in files
        if _imports(f) & set(forbidden)
    }
    assert bad == {}


RAY_ALLOWED = {"analysis/sweep_ray.py", "benchmarks/sweep.py"}
"""Ray is the sweep's optional engine: only its module (and its benchmark) import it; the
controller cannot (CONTROLLER_FORBIDDEN is checked by module in a fresh interpreter)."""


def test_only_the_ray_engine_imports_ray() -> None:
    files = [f for p in ("phrilab", "server", "analysis", "benchmarks")
             for f in sorted((ROOT / p).rglob("*.py"))]  # fmt: skip
    users = {str(f.relative_to(ROOT)) for f in files if "ray" in _imports(f)}
    assert users <= RAY_ALLOWED and "analysis/sweep_ray.py" in users


def test_every_controller_module_loads_numpy_alone() -> None:
    """Each controller module (and the CLI's `controller` and `sim-robot` verbs) imported on
    its own in a fresh interpreter: none of the forbidden packages ends up in sys.modules."""
    modules = [*_modules("controller"), "phrilab.commands.controller", "phrilab.commands.sim_robot"]
    code = (
        "import importlib, json, subprocess, sys\n"
        f"forbidden = {set(CONTROLLER_FORBIDDEN)!r}\n"
        "out = {}\n"
        f"for m in {modules!r}:\n"
        "    r = subprocess.run([sys.executable, '-c', 'import importlib, sys, json; '\n"
        "        f'importlib.import_module({m!r}); '\n"
        "        'print(json.dumps(sorted({k.split(\".\")[0] for k in sys.modules})))'],\n"
        "        capture_output=True, text=True)\n"
        "    if r.returncode:\n"
        "        out[m] = r.stderr.strip().splitlines()[-1:]\n"
        "    else:\n"
        "        bad = sorted(set(json.loads(r.stdout)) & forbidden)\n"
        "        if bad: out[m] = bad\n"
        "print(json.dumps(out))\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout) == {}
    assert len(modules) > 30
