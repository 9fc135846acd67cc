"""Time decides through the project's clock (drivers/clock.py), never the host's.

Every read of the host's clock (`time.sleep`, `time.monotonic`, `time.perf_counter`, `time.time`, and
their `_ns` forms) in the control path — the drivers, the twins, the executor — must either go
through a Clock or be marked on its line as `# wall time: <why>`, for a figure or a log that reports
wall time and never feeds a decision. drivers/clock.py itself is where host time enters.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONTROL_PATH = ["drivers", "server/executor"]
HOST_CLOCK_ENTRY = {"drivers/clock.py", "drivers/virtual_clock.py"}
HOST_TIME_FUNCTIONS = {"sleep", "monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns", "time", "time_ns"}
MARK = "# wall time:"


def _modules() -> list[Path]:
    files: list[Path] = []
    for folder in CONTROL_PATH:
        files += sorted((ROOT / folder).rglob("*.py"))
    return [f for f in files if f.relative_to(ROOT).as_posix() not in HOST_CLOCK_ENTRY]


def host_clock_uses(source: str) -> list[tuple[int, str]]:
    """(line, call) of every unmarked read of the host's clock in `source`."""
    tree = ast.parse(source)
    lines = source.splitlines()
    imported_as: dict[str, str] = {}  # local name → time function, from `from time import x as y`
    modules = {"time"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules |= {alias.asname or alias.name for alias in node.names if alias.name == "time"}
        elif isinstance(node, ast.ImportFrom) and node.module == "time":
            imported_as.update({alias.asname or alias.name: alias.name for alias in node.names
                                if alias.name in HOST_TIME_FUNCTIONS})
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        name = None
        if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id in modules \
                and func.attr in HOST_TIME_FUNCTIONS:
            name = f"time.{func.attr}"
        elif isinstance(func, ast.Name) and func.id in imported_as:
            name = f"time.{imported_as[func.id]}"
        if name is not None and MARK not in lines[node.lineno - 1]:
            found.append((node.lineno, name))
    return found


def test_the_checker_finds_every_spelling_and_honours_the_mark():
    source = ("import time\nimport time as t\nfrom time import monotonic as mono, sleep\n"
              "time.sleep(1)\nt.perf_counter()\nmono()\nsleep(0)\n"
              "x = time.perf_counter()  # wall time: a report\nclock.sleep_s(1)\n")
    assert host_clock_uses(source) == [(4, "time.sleep"), (5, "time.perf_counter"), (6, "time.monotonic"),
                                       (7, "time.sleep")]


@pytest.mark.parametrize("path", _modules(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_the_control_path_reads_time_only_through_the_clock(path: Path):
    uses = host_clock_uses(path.read_text())
    assert not uses, (f"{path.relative_to(ROOT)} reads the host's clock at {uses}: use the lab's Clock "
                      f"(drivers/clock.py), or mark a wall-time report with '{MARK} <why>'")
