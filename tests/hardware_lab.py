"""A hardware-mode console for tests (issue 19): `mothership serve` in hardware mode as its own process,
its devices on TCP sockets served by `mothership twin` processes, its cameras replaying a folder.

Shared by tests/server/test_missing_devices.py (through the API) and
tests/browser/test_not_ready_console.py (through Chromium). Every process is stopped by its PID:
`Twin.kill()` and `Console.close()`, which callers run in a finally or a fixture's teardown.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
TWINS = {"robot": ("robot", 0), "linear": ("linear", 1), "servo_1": ("epos", 3), "servo_2": ("epos", 3),
         "servo_3": ("epos", 3), "servo_4": ("epos", 3)}


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port() -> int:
    """A port a twin or a console will listen on later, picked below the kernel's ephemeral range. A
    port from bind(0) is in that range, and between the pick and the twin's bind another test's
    outgoing connection may take it as its local port (seen: "Address already in use" under xdist)."""
    high = min(_ephemeral_low(), 32768)
    for _ in range(500):
        port = random.randrange(20000, high)
        with socket.socket() as probe:
            try:
                probe.bind((HOST, port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in 20000–{high}")


def wait_for(what: str, check: Callable[[], Any], timeout_s: float = 60.0, poll_s: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = check()
        except (OSError, urllib.error.URLError) as error:  # the console is not listening yet
            last = error
        else:
            if last:
                return last
        time.sleep(poll_s)
    raise AssertionError(f"{what}: not within {timeout_s} s (last: {last!r:.600})")


class Twin:
    """`mothership twin KIND --listen socket://127.0.0.1:PORT` as its own process."""

    def __init__(self, kind: str, seed: int, port: int, log_dir: Path) -> None:
        self.kind, self.seed, self.port, self.log_dir = kind, seed, port, log_dir
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"socket://{HOST}:{self.port}"

    def start(self) -> Twin:
        log = open(self.log_dir / f"twin-{self.kind}-{self.port}.log", "ab")  # noqa: SIM115 - the process keeps it
        self.process = subprocess.Popen([sys.executable, "-m", "server.cli", "twin", self.kind, "--listen", self.url,
                                         "--seed", str(self.seed)], cwd=ROOT, stdout=subprocess.PIPE, stderr=log)
        return self

    def wait_listening(self) -> None:
        assert self.process is not None and self.process.stdout is not None
        line = self.process.stdout.readline().decode().strip()  # the URL, once it listens
        assert line == self.url, f"the {self.kind} twin printed {line!r}"

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)  # as a cable pulled: no goodbye on the socket
            self.process.wait(10)
        self.process = None


class Console:
    """`mothership serve` in hardware mode; `api()` signs in with the admin token (operator and more)."""

    def __init__(self, config: Path, work: Path) -> None:
        self.port = free_port()
        self.data_dir = work / "data"
        self.output = work / "serve.log"
        with open(self.output, "wb") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "server.cli", "serve", "--config", str(config), "--data-dir", str(self.data_dir),
                 "--host", HOST, "--port", str(self.port), "--viser-port", "0"],
                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OPENCV_LOG_LEVEL": "ERROR"})
        token = self.data_dir / "admin-token"
        try:
            wait_for("the console answers /health", lambda: self.process.poll() is not None
                     or (token.exists() and self._health()), 90)
            assert self.process.poll() is None, f"the console exited {self.process.returncode}:\n{self.text()}"
            self.token = token.read_text().strip()
        except BaseException:
            self.close()  # no console left behind by a failed start
            raise

    @property
    def base_url(self) -> str:
        return f"http://{HOST}:{self.port}"

    def _health(self) -> bool:
        with urllib.request.urlopen(f"http://{HOST}:{self.port}/api/v1/health", timeout=5) as answer:
            return answer.status == 200

    def api(self, method: str, path: str, body: Any = None) -> tuple[int, Any]:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(f"http://{HOST}:{self.port}/api/v1{path}", data=data, method=method,
                                         headers={"Authorization": f"Bearer {self.token}",
                                                  "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=60) as answer:
                return answer.status, json.loads(answer.read() or b"null")
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read() or b"null")

    def state(self) -> dict[str, Any]:
        status, body = self.api("GET", "/state")
        assert status == 200, body
        return body

    def text(self) -> str:
        return self.output.read_text(errors="replace")

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)


def write_replay_frames(folder: Path) -> Path:
    """One blank stereo pair for the replay cameras, the size of the shipped calibration's cameras (sim_lab.yaml)."""
    for side in ("left", "right"):
        assert cv2.imwrite(str(folder / f"{side}01.png"), np.zeros((1024, 1360), np.uint8))
    return folder


def hardware_config(path: Path, ports: dict[str, int], *, replay: Path,
                    calibration: str = "calibration/sim_lab.yaml") -> Path:
    """A hardware-mode config (as config/hardware.example.toml) with every device on a local socket."""
    import tomllib  # noqa: PLC0415

    from drivers.lab import PTY_TWIN_TIMEOUT_FLOOR_S  # noqa: PLC0415

    table = tomllib.loads((ROOT / "config" / "default.toml").read_text())
    table["mode"] = "hardware"
    table.pop("sim", None)
    table["calibration"]["file"] = calibration
    for key, port in ports.items():
        device = table["devices"][key]
        device["port"] = f"socket://{HOST}:{port}"
        # twins share this host's cores: the read-timeout floors the lab gives its own twin links
        for name, floor_s in PTY_TWIN_TIMEOUT_FLOOR_S.get(str(device.get("type")), {}).items():
            device[name] = max(float(device.get(name, 0.0)), floor_s)
    table["devices"]["cameras"] = {"type": "replay", "folder": str(replay), "fps": 5.0, "loop": True, "cache": True}
    path.write_text(_toml(table))
    return path


def _toml(table: dict[str, Any], prefix: str = "") -> str:
    scalars = [f"{key} = {json.dumps(value)}" for key, value in table.items() if not isinstance(value, dict)]
    tables = [(key, value) for key, value in table.items() if isinstance(value, dict)]
    text = "\n".join(scalars) + "\n"
    for key, value in tables:
        name = f"{prefix}{key}"
        text += f"\n[{name}]\n" + _toml(value, f"{name}.")
    return text


def start_twins(twins: list[Twin]) -> None:
    for twin in twins:
        twin.start()
    for twin in twins:
        twin.wait_listening()


def assert_no_traceback(console: Console) -> None:
    text = console.text()
    assert "Traceback" not in text and "Application startup failed" not in text, text
