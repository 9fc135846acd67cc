"""server/malloc_tuning.py: the glibc settings `mothership serve` makes, in a child process so this
test run's own allocator is left alone."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

CHILD = """
import json, os, subprocess, sys
from server.malloc_tuning import tune_malloc
applied = tune_malloc()  # glibc's mallopt answers 1 for a setting it took
# a process this one starts afterwards (as serve spawns the render child) inherits the settings
grandchild = subprocess.run([sys.executable, "-c", "import json, os; print(json.dumps({k: v for k, v in "
                             "os.environ.items() if k.startswith('MALLOC_')}))"], capture_output=True, text=True,
                            check=True)
print(json.dumps({"applied": applied, "children": json.loads(grandchild.stdout)}))
"""


def run_child(env_extra: dict[str, str]) -> dict:
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")} | env_extra
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, timeout=60, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_serve_fixes_the_mmap_threshold_and_caps_the_arenas_for_itself_and_its_children():
    result = run_child({})
    assert result["applied"] == {"mmap_threshold_bytes": 256 * 1024, "arena_max": 4}
    assert result["children"] == {"MALLOC_MMAP_THRESHOLD_": str(256 * 1024), "MALLOC_ARENA_MAX": "4"}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_the_operators_environment_wins():
    result = run_child({"MALLOC_ARENA_MAX": "2"})
    assert result["applied"] == {"mmap_threshold_bytes": 256 * 1024}
    assert result["children"] == {"MALLOC_MMAP_THRESHOLD_": str(256 * 1024), "MALLOC_ARENA_MAX": "2"}
    result = run_child({"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_ARENA_MAX": "2"})
    assert result["applied"] == {}
    assert result["children"] == {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_ARENA_MAX": "2"}


def test_elsewhere_nothing_is_changed(monkeypatch):
    from server import malloc_tuning

    monkeypatch.setattr(malloc_tuning.sys, "platform", "darwin")
    assert malloc_tuning.tune_malloc({}) == {}
