"""A real `mothership serve` process as the console benchmark drives it (server/bench/bench_console.py):
started with a clean environment on free ports, waited for (health, then bring-up), signed in with
tokens of its own, closed with every process it started; and a measurement window over its process
tree's CPU (and its threads') and the frames stream clients received."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import httpx

from server.bench.console_probe import (Served, StreamCounter, clean_environment, free_port, mothership_command,
                                        thread_cpu_s, tree_cpu_s)

__all__ = ["HOST", "Console", "Window", "log"]

HOST = "127.0.0.1"


def log(message: str) -> None:
    print(f"    console: {message}", file=sys.stderr, flush=True)


# -- a serve process -------------------------------------------------------------------------------

class Console:
    """`mothership serve` as a user starts it, in a fresh data dir, on free ports."""

    def __init__(self, work: Path, label: str, *, config: Path | None = None,
                 env_extra: dict[str, str] | None = None) -> None:
        from drivers.config_files import project_root  # noqa: PLC0415

        self.label = label
        self.data_dir = work / f"{label}-data"
        self.port, self.viser_port = free_port(), free_port()
        env, self.dropped_env = clean_environment()
        env.update(env_extra or {})
        self.command = [*mothership_command(), "serve", "--data-dir", str(self.data_dir), "--host", HOST,
                        "--port", str(self.port), "--viser-port", str(self.viser_port)]
        if config is not None:
            self.command += ["--config", str(config)]
        self.started = time.monotonic()
        self.process = Served(self.command, cwd=project_root(), log_dir=work, name=f"serve-{label}", env=env)
        self.pid = self.process.pid
        self.base = f"http://{HOST}:{self.port}"
        self.admin = self.viewer = self.operator = ""
        self.ready_s = self.bringup_s = float("nan")
        self.bringup: dict[str, Any] = {}

    def _alive(self) -> None:
        if self.process.proc.poll() is not None:
            raise RuntimeError(f"mothership serve ({self.label}) exited with {self.process.proc.returncode}; "
                               f"{self.process.log_tail()}")

    def wait_ready(self, timeout_s: float = 180.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            self._alive()
            try:
                if httpx.get(f"{self.base}/api/v1/health", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"mothership serve ({self.label}) did not answer /api/v1/health in "
                                   f"{timeout_s:g} s; {self.process.log_tail()}")
            time.sleep(0.25)
        self.ready_s = time.monotonic() - self.started
        token_file = self.data_dir / "admin-token"
        while not token_file.exists():
            self._alive()
            if time.monotonic() > deadline:
                raise RuntimeError(f"no {token_file} after start")
            time.sleep(0.1)
        self.admin = token_file.read_text().strip()
        self.viewer = self._token("viewer")
        self.operator = self._token("operator")

    def _token(self, role: str) -> str:
        response = httpx.post(f"{self.base}/api/v1/auth/tokens", json={"role": role, "name": f"bench-{role}"},
                              headers={"Authorization": f"Bearer {self.admin}"}, timeout=10.0)
        response.raise_for_status()
        return response.json()["token"]

    def state(self) -> dict[str, Any]:
        response = httpx.get(f"{self.base}/api/v1/state", headers={"Authorization": f"Bearer {self.viewer}"},
                             timeout=10.0)
        response.raise_for_status()
        return response.json()

    def wait_bringup(self, timeout_s: float = 300.0) -> None:
        """Until bring-up (homing, neutral) is over: done, failed or not needed. (The cameras may be idle:
        the hub grabs only while a consumer wants frames.)"""
        deadline = time.monotonic() + timeout_s
        while True:
            self._alive()
            state = self.state()
            self.bringup = state.get("bringup") or {}
            if self.bringup.get("state") != "running":
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"bring-up of serve ({self.label}) not over in {timeout_s:g} s: {self.bringup}")
            time.sleep(0.5)
        self.bringup_s = time.monotonic() - self.started
        if self.bringup.get("state") == "failed":
            log(f"bring-up FAILED on {self.label}: {self.bringup.get('error')}")

    def info(self) -> dict[str, Any]:
        return {"command": " ".join(self.command), "ready_after_s": round(self.ready_s, 2),
                "bringup_over_after_s": round(self.bringup_s, 2), "bringup": self.bringup,
                "env_dropped": self.dropped_env}

    def close(self) -> None:
        self.process.close()


# -- measurement windows ---------------------------------------------------------------------------

class Window:
    """CPU of the serve tree (and optional others), frames of the stream counters, over one interval."""

    def __init__(self, pid: int, counters: list[StreamCounter] = (), others: list[int] = ()) -> None:
        self.pid, self.counters, self.others = pid, list(counters), list(others)

    def start(self) -> None:
        self.t0, self.cpu0, self.client0 = time.monotonic(), tree_cpu_s(self.pid), time.process_time()
        self.frames0 = [c.frames for c in self.counters]
        self.others0 = sum(tree_cpu_s(p) for p in self.others)
        self.threads0 = thread_cpu_s(self.pid)
        self.root0 = tree_cpu_s(self.pid, descendants=False, reaped=False)

    def stop(self) -> dict[str, Any]:
        t1, cpu1, client1 = time.monotonic(), tree_cpu_s(self.pid), time.process_time()
        threads1 = thread_cpu_s(self.pid)
        root1 = tree_cpu_s(self.pid, descendants=False, reaped=False)
        wall = t1 - self.t0
        per_thread = sorted(((threads1[t] - self.threads0.get(t, 0.0)) / wall, t) for t in threads1)[::-1]
        result = {"seconds": wall, "cores": (cpu1 - self.cpu0) / wall,
                  "client_cores": (client1 - self.client0) / wall,
                  "fps": [(c.frames - f0) / wall for c, f0 in zip(self.counters, self.frames0)],
                  # which threads of the serve process: its main thread runs the event loop (uvicorn)
                  "threads_cores": {("main" if t == self.pid else str(t)): round(c, 3) for c, t in per_thread[:5]},
                  "threads_alive": len(threads1),
                  # the serve process's own CPU not in any thread alive at the end: threads that ended
                  "ended_threads_cores": round((root1 - self.root0) / wall - sum(c for c, _ in per_thread), 3)}
        if self.others:
            result["others_cores"] = (sum(tree_cpu_s(p) for p in self.others) - self.others0) / wall
        return result
