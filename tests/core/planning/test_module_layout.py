"""The planning package's module layout: the old import paths still give the same objects, and no
module needs a function-level import of another to dodge an import cycle (plan ↔ transfer had two)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import core.planning.mothership as mothership
import core.planning.plan as plan
from core.planning import model, retrieval, sampling, stall_tracking, step_builders, validation

PACKAGE = Path(mothership.__file__).resolve().parent


def test_plan_re_exports_the_model_sampling_and_validation_names():
    homes = (model, sampling, validation)
    for name in plan.__all__:
        home = [m for m in homes if name in m.__all__]
        assert len(home) == 1, name
        assert getattr(plan, name) is getattr(home[0], name)


def test_mothership_keeps_the_names_imported_from_it():
    assert mothership.plan_retrieval is retrieval.plan_retrieval
    assert mothership.plan_park is retrieval.plan_park
    assert mothership.PAD_OUTPUTS is step_builders.PAD_OUTPUTS
    assert mothership._robot_step is step_builders.robot_step     # tests/core/planning/test_transfer.py
    assert mothership._track_step is stall_tracking.track_step    # server/executor/executor.py
    assert mothership.DeviceState is model.DeviceState
    for name in mothership.__all__:
        assert hasattr(mothership, name), name


def test_no_planning_module_imports_planning_inside_a_function():
    late = []
    for path in sorted(PACKAGE.glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for inner in ast.walk(node):
                    if isinstance(inner, ast.ImportFrom) and (inner.module or "").startswith("core.planning"):
                        late.append(f"{path.name}:{inner.lineno} {inner.module}")
    assert not late, late


@pytest.mark.parametrize("module", ["transfer", "validation", "sampling", "stall_tracking", "retrieval", "plan"])
def test_each_module_imports_first_on_its_own(module):
    # a fresh interpreter: an import cycle shows up only when its other end is not loaded yet
    subprocess.run([sys.executable, "-c", f"import core.planning.{module}"], check=True, cwd=PACKAGE.parents[1])
