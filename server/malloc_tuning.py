"""glibc malloc settings for the long-running console process (`mothership serve`).

The console allocates a camera frame pair (a few MB of numpy arrays) 15 times a second on the grabber's
thread and frees each one later on whichever thread dropped its last reference. glibc raises its mmap
threshold to the size of the largest block freed (the "dynamic" threshold), so after the first frames
every new frame comes from a thread's heap arena instead of its own mapping, and the arenas fragment:
the soak bench (`mothership bench --only soak`) measured the serve process's RSS growing ~5 MB a job with
no Python object left behind (tracemalloc: under 1 MB). A fixed threshold keeps large blocks in their own
mappings, returned to the system when freed; a cap on the arenas bounds the per-thread heaps.

Only where glibc is the C library (Linux); elsewhere, or when MALLOC_MMAP_THRESHOLD_ / MALLOC_ARENA_MAX
are set in the environment (the operator's choice wins), nothing is changed.

What was set is also put in the environment, which glibc reads when a process starts: the console's
children (the simulated cameras' spawned render process, drivers/sim/render/worker.py, which receives a
frame pair's worth of arrays every frame too) start with the same settings.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["MMAP_THRESHOLD_BYTES", "ARENA_MAX", "tune_malloc"]

M_MMAP_THRESHOLD = -3  # glibc <malloc.h>
M_ARENA_MAX = -8
MMAP_THRESHOLD_BYTES = 256 * 1024  # a frame (≥ 1 MB) is far above it; the small objects of Python far below
ARENA_MAX = 4


def tune_malloc(environ: dict[str, str] | None = None) -> dict[str, int]:
    """Apply the settings (call early, before the console's threads start and before any child is spawned);
    returns what was set, and writes it into `environ` (default: this process's environment, for children)."""
    environ = os.environ if environ is None else environ
    if not sys.platform.startswith("linux"):
        return {}
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return {}
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    applied: dict[str, int] = {}
    if "MALLOC_MMAP_THRESHOLD_" not in environ and mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1:
        applied["mmap_threshold_bytes"] = MMAP_THRESHOLD_BYTES
        environ["MALLOC_MMAP_THRESHOLD_"] = str(MMAP_THRESHOLD_BYTES)
    if "MALLOC_ARENA_MAX" not in environ and mallopt(M_ARENA_MAX, ARENA_MAX) == 1:
        applied["arena_max"] = ARENA_MAX
        environ["MALLOC_ARENA_MAX"] = str(ARENA_MAX)
    return applied
