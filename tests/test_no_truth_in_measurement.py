"""No truth in the measurement path (issue 15, item 2): what measures the teats and decides on them —
core/, the estimation, the live tracker, the executor — never reads the simulated world. The world's
truth is for `/api/v1/sim/*`, the benchmarks' scoring and the tests.

A static check on the source (the AST: names and attributes, not comments or strings). Two executor
modules are the simulation's own devices and say so: `cups.py`'s WorldCups is the simulated cup
sensor (a milk-line vacuum on hardware) and its scoring; `teat_watch.py` is the old benchmarks'
truth watch, kept as `MOTHERSHIP_BENCH_EXECUTOR_WATCH=truth` for comparison and for executor tests;
`prepare.py`'s `return_cups_to_stand` puts the simulated cups back on their stand between cows (a
benchmark's and a test's reset; `__init__` re-exports these).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the world's truth: its object, its true-state readers, the simulation's packages
TRUTH_NAMES = {"world", "true_tips_robot", "true_pixels", "true_stereo_rig", "true_marker_robot", "probe_tips",
               "camera_poses", "joint_state", "teat_geometry", "checkerboard_corners_robot", "sim_teat_watch",
               "platform_teat_watch"}
SIM_SENSORS = {"server/executor/cups.py", "server/executor/teat_watch.py", "server/executor/__init__.py",
               "server/executor/prepare.py"}
MEASUREMENT = sorted({p.relative_to(ROOT).as_posix() for p in (ROOT / "core").rglob("*.py")}
                     | {p.relative_to(ROOT).as_posix() for p in (ROOT / "server" / "executor").glob("*.py")}
                     | {"server/estimation.py", "server/live_tracking.py", "server/tracking_on_demand.py",
                        "server/routers/jobs.py", "server/routers/selection.py", "server/routers/detect.py",
                        "server/routers/auto_apply.py", "server/stall_prediction.py", "drivers/platform.py"})


def _truth_uses(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        name = None
        if isinstance(node, ast.Name):
            name = node.id
        elif isinstance(node, ast.Attribute):
            name = node.attr
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            modules = [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
            names = [a.name for a in node.names] if isinstance(node, ast.ImportFrom) else []
            if any(m.startswith("drivers.sim") for m in modules) or TRUTH_NAMES & set(names):
                found.append(f"line {node.lineno}: import {', '.join(modules + names)}")
            continue
        if name in TRUTH_NAMES:
            found.append(f"line {node.lineno}: {name}")
    return found


@pytest.mark.parametrize("module", [m for m in MEASUREMENT if m not in SIM_SENSORS])
def test_measurement_code_never_reads_the_worlds_truth(module):
    path = ROOT / module
    assert path.exists(), f"{module}: listed as measurement code but missing (update the list)"
    assert _truth_uses(path) == [], f"{module} reads the simulated world's truth"


def test_the_check_sees_a_truth_read():
    """The check itself: the simulated cup sensor does read the world (so the scan finds such reads)."""
    assert any("world" in use for use in _truth_uses(ROOT / "server/executor/cups.py"))


def test_the_console_and_the_executor_bench_decide_on_the_camera_tracker():
    import server.bench.bench_executor as bench  # noqa: PLC0415

    assert bench.WATCH == "vision"  # its default: MOTHERSHIP_BENCH_EXECUTOR_WATCH=truth only to compare
    for module in ("server/services.py", "server/routers/jobs.py", "server/app.py"):
        assert "teat_watch import" not in (ROOT / module).read_text() and "sim_teat_watch" not in (ROOT / module).read_text()
