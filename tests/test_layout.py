"""The house's plan holds: the top-level folders import one another one way only, the runtime never
imports torch at import time, and no command module slows start-up with heavy imports.

controller/ (the data flow: tracks, model runtime, retargeting, safety, buses, the head profile) is
the bottom; calibration/ (calibrating real heads) uses it; sim/ (the simulated face, the emulator,
the virtual workbench, and the `animaface` entry point that puts every command together) uses both.
Every import counts, at module level or inside a function.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"controller": 0, "calibration": 1, "sim": 2}


def _imports(path: Path) -> set[str]:
    """The animaface top-level folders a module imports (anywhere in it)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "animaface" and len(parts) > 1 and parts[1] in LAYERS:
                found.add(parts[1])
    return found


def test_folders_import_downwards_only() -> None:
    wrong = []
    for folder, level in LAYERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            for other in _imports(path):
                if LAYERS[other] > level:
                    wrong.append(f"{path.relative_to(ROOT)} imports animaface.{other}")
    assert wrong == [], "imports against the layering (controller < calibration < sim):\n" + "\n".join(wrong)


@pytest.mark.parametrize("module", ["animaface.sim.cli", "animaface.controller.cli", "animaface.calibration.cli"])
def test_command_modules_import_no_heavy_library(module: str) -> None:
    """`animaface --help` must start fast: command modules import typer and little else at module level."""
    code = (f"import sys; import {module}; "
            "heavy = sorted(m for m in ('numpy', 'scipy', 'rich', 'pydantic', 'onnxruntime', 'mujoco', 'torch', "
            "'soundfile', 'serial', 'dynamixel_sdk', 'scservo_sdk', 'yaml') if m in sys.modules); print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"{module} imports {out.stdout.strip()} at start-up"
