"""The simulated cameras' renderer in a child process, so the console's process carries only the product.

On hardware the console reads frames a camera driver delivers; in simulation the same process also
renders them: ~10 ms of numpy a pair, much of it Python holding the interpreter's lock, competing on
a 2-core laptop with the operator's requests (a selection's p99 doubles). `RenderWorker` moves the
rendering into a spawned child: the parent sends each frame's inputs — the camera pose, the world's
scene of that instant (a few kB pickled), the effects and the noise seed — and the child renders
with its own CameraRenderer per camera and writes the image into shared memory, which the parent
copies out. The image is the same as an in-process render: the renderer is the same code, the scene
the same values, the noise seeded from the same (seed, frame id, side).

The child ends when its parent does (its pipe closes) or on `close()`. The shared segments' names are
removed as soon as both sides have mapped them, so no process death leaves one in /dev/shm.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
from multiprocessing import shared_memory
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["RenderWorker", "RenderWorkerError"]

SIDES = ("left", "right")
START_TIMEOUT_S = 60.0     # spawning imports numpy, OpenCV and the renderer: seconds on a slow machine
RENDER_TIMEOUT_S = 30.0    # one pair; far beyond a render's ~10 ms, only a hung child takes this long


class RenderWorkerError(RuntimeError):
    """The render process failed or is gone (the camera hub reports it as a camera fault)."""


class RenderWorker:
    """Renders frames of the cameras `models` ({side: CameraModel}) in a child process."""

    def __init__(self, models: dict[str, Any]) -> None:
        self._shapes: dict[str, tuple[int, ...]] = {}
        self._memory: dict[str, shared_memory.SharedMemory] = {}
        for side, model in models.items():
            # room for a colour image; a greyscale one uses the first third
            size = int(model.width_px) * int(model.height_px) * 3
            self._memory[side] = shared_memory.SharedMemory(create=True, size=size)
        context = multiprocessing.get_context("spawn")  # never fork a threaded server
        self._conn, child_end = context.Pipe()
        self._process = context.Process(target=_serve, name="mothership-render",
                                        args=(child_end, models, {s: m.name for s, m in self._memory.items()}),
                                        daemon=True)
        self._process.start()
        child_end.close()
        self._lock = threading.Lock()  # one request at a time on the pipe
        if not self._conn.poll(START_TIMEOUT_S):
            self.close()
            raise RenderWorkerError(f"the render process did not start within {START_TIMEOUT_S:g} s")
        ready = self._conn.recv()
        if ready != "ready":
            self.close()
            raise RenderWorkerError(f"the render process failed to start: {ready}")
        # Both processes have the segments mapped: their names can go now (the memory stays until both
        # unmap), so nothing is left in /dev/shm however either process ends, even by SIGKILL.
        for memory in self._memory.values():
            memory.unlink()

    def render(self, jobs: list[tuple[str, Any, Any, Any, tuple[int, ...]]]) -> list[NDArray[np.uint8]]:
        """Images for jobs (side, T_camera_robot, scene, effects, noise seed), rendered in order."""
        with self._lock:
            if self._conn.closed:
                raise RenderWorkerError("the render process is closed")
            try:
                self._conn.send(jobs)
                if not self._conn.poll(RENDER_TIMEOUT_S):
                    raise RenderWorkerError(f"the render process did not answer within {RENDER_TIMEOUT_S:g} s")
                reply = self._conn.recv()
            except (EOFError, OSError, BrokenPipeError) as error:
                raise RenderWorkerError(f"the render process is gone ({type(error).__name__}: {error}); "
                                        f"exit code {self._process.exitcode}") from None
            if isinstance(reply, str):
                raise RenderWorkerError(f"the render process failed: {reply}")
            images = []
            for (side, *_), (shape, dtype) in zip(jobs, reply):
                buffer = self._memory[side].buf
                images.append(np.ndarray(shape, dtype=np.dtype(dtype), buffer=buffer).copy())
            return images

    def close(self) -> None:
        try:
            if not self._conn.closed:
                try:
                    self._conn.send(None)
                except (OSError, BrokenPipeError):
                    pass
                self._conn.close()
        finally:
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(5.0)
            for memory in self._memory.values():
                memory.close()
                try:
                    memory.unlink()  # only if the child never started (else unlinked then)
                except FileNotFoundError:
                    pass
            self._memory.clear()


def _serve(conn: Any, models: dict[str, Any], memory_names: dict[str, str]) -> None:
    """The child: one CameraRenderer per camera; each request a list of frames, answered in order."""
    # Ctrl-C in a terminal reaches the whole process group: the console shuts down and closes the
    # pipe, which ends this loop; the child itself must not die mid-frame with a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        from drivers.sim.render.renderer import CameraRenderer  # noqa: PLC0415 - imported in the child

        renderers = {side: CameraRenderer(model) for side, model in models.items()}
        # the parent owns the segments and unlinks them; a spawned child shares its resource tracker, so
        # mapping them here registers nothing new
        memory = {side: shared_memory.SharedMemory(name=name) for side, name in memory_names.items()}
    except Exception as error:  # noqa: BLE001 - told to the parent, which raises it
        conn.send(f"{type(error).__name__}: {error}")
        return
    conn.send("ready")
    while True:
        try:
            jobs = conn.recv()
        except (EOFError, OSError):
            break  # the parent is gone
        if jobs is None:
            break
        try:
            shapes = []
            for side, T_camera_robot, scene, effects, seed in jobs:
                image = renderers[side].render(T_camera_robot, scene, effects, np.random.default_rng(list(seed)))
                target = np.ndarray(image.shape, dtype=image.dtype, buffer=memory[side].buf)
                target[...] = image
                shapes.append((image.shape, image.dtype.str))
            conn.send(shapes)
        except Exception as error:  # noqa: BLE001 - the parent raises it as a camera fault
            conn.send(f"{type(error).__name__}: {error}")
    for segment in memory.values():
        segment.close()
