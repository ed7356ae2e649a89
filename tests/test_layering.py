"""Imports run only downward: every module of almpc imports only from packages on lower floors
(or its own package). The floors are the architecture (docs/architecture.md of the project)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "almpc"

# Floor of each top-level package/module of almpc, from the ground up.
FLOORS = {
    "__init__": 0, "__main__": 11, "io": 0, "geometry": 0,
    "systems": 1,
    "sim": 2, "models": 2, "trajectories": 2,
    "data": 3, "uncertainty": 3, "plants": 3,  # plants: other simulators, on almpc.sim's onboard loop
    "learning": 4,
    "evaluation": 5,
    "control": 6,
    "flight": 7,
    "experiments": 8,
    "benchmarks": 9,
    "reproduce": 9.5,  # above experiments and benchmarks, below cli
    "cli": 10,
}


def _package(path: Path) -> str:
    rel = path.relative_to(SRC)
    return rel.parts[0].removesuffix(".py")


def _imports(path: Path, depth: int | None = None) -> list[tuple[int, str]]:
    """(line, top-level almpc package) of every almpc import in ``path`` (lazy imports included);
    ``depth``: folders between ``path`` and almpc (default: from its place under src/almpc)."""
    depth = len(path.relative_to(SRC).parts) - 1 if depth is None else depth
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and \
                (node.module == "almpc" or node.module.startswith("almpc.")):
            parts = node.module.split(".")
            if len(parts) > 1:
                out.append((node.lineno, parts[1]))
            else:
                out += [(node.lineno, alias.name) for alias in node.names if alias.name in FLOORS]
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            if node.level > depth:
                out.append((node.lineno, "<relative import above almpc>"))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[1]) for a in node.names
                    if a.name.startswith("almpc.") and len(a.name.split(".")) > 1]
    return out


MODULES = sorted(SRC.rglob("*.py"))


def test_every_package_has_a_floor():
    packages = {_package(p) for p in MODULES}
    assert packages <= set(FLOORS), f"packages without a floor: {sorted(packages - set(FLOORS))}"


def _upward(own: str, imports: list[tuple[int, str]]) -> list[str]:
    return [f"line {line}: {own} (floor {FLOORS[own]}) imports {target} (floor {FLOORS.get(target)})"
            for line, target in imports
            if target != own and target != "__version__" and FLOORS.get(target, 99) >= FLOORS[own]]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(SRC)))
def test_imports_run_only_downward(path):
    upward = _upward(_package(path), _imports(path))
    assert not upward, "\n".join(upward)


def test_the_rule_catches_upward_imports(tmp_path):
    """The check itself can fail: a systems module importing control (also lazily, in a function),
    a same-floor neighbour, or ``from almpc import flight`` is flagged; geometry is not."""
    probe = tmp_path / "probe.py"
    probe.write_text("import numpy\nfrom almpc.geometry import quaternion\n"
                     "def f():\n    from almpc.control.controllers import make_controller\n"
                     "from almpc.models import mlp\nfrom almpc import flight\n")
    flagged = [text.split(" imports ")[1].split(" ")[0] for text in _upward("sim", _imports(probe, depth=1))]
    assert sorted(flagged) == ["control", "flight", "models"]


# Modules issue 9 renamed or removed: the second runner, the thrusts-only RotorPy bridge (now
# almpc.plants.rotorpy) and modules not named for what they hold.
GONE = ("sim_runner.py", "sim/rotorpy_bridge.py", "learning/beyond.py", "learning/studies.py",
        "evaluation/harness.py", "data/sim.py", "uncertainty/fast.py")


def test_one_runner_and_modules_named_for_what_they_hold():
    import re

    from almpc.control.controllers import CONTROLLER_NAMES

    present = {p.relative_to(SRC).as_posix() for p in MODULES}
    assert not [g for g in GONE if g in present or any(p.endswith(f"/{g}") for p in present)]
    defining = [p.relative_to(SRC).as_posix() for p in MODULES
                if re.search(r"^def make_controller\(", p.read_text(), flags=re.M)]
    assert defining == ["control/controllers.py"]  # one registry, the geometric controller in it
    assert "geometric" in CONTROLLER_NAMES
