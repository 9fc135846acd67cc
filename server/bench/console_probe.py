"""What the console bench (server/bench/bench_console.py) measures with: pure helpers and light clients.

- `tree_cpu_s(pid)`: CPU seconds of a process and all its descendants, read from /proc (no psutil);
- `percentile_ms(samples_s, q)`: a percentile of durations in seconds, in milliseconds;
- `dump_toml(table)`: a small TOML writer for the configs the bench hands `mothership serve`;
- `RawHttp`, `read_mjpeg`: minimal HTTP/1.1 clients over asyncio streams. On a 2-core machine the
  clients share the cores with the server, so they are kept cheap (httpx costs ~1 ms of client CPU
  per request, which a loaded host would show as server latency);
- `Served`: a `mothership serve` (or any command's) process run as a user runs it, stopped with its
  whole process tree (SIGTERM, then SIGKILL after a deadline).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_TICK_S = os.sysconf("SC_CLK_TCK")
BOUNDARY = b"--mothershipframe\r\n"  # server/routers/cameras.py


# -- /proc ----------------------------------------------------------------------------------------

def _stat_fields(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name (state is [0], ppid [1]); None if gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    return text.rsplit(")", 1)[1].split()


def process_tree(root: int) -> list[int]:
    """`root` and every live descendant (children of children too), from the ppid of /proc/*/stat."""
    children: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            fields = _stat_fields(int(entry.name))
            if fields is not None:
                children.setdefault(int(fields[1]), []).append(int(entry.name))
    tree: list[int] = []
    todo = [root] if _stat_fields(root) is not None else []
    while todo:
        pid = todo.pop()
        tree.append(pid)
        todo.extend(children.get(pid, ()))
    return tree


def tree_cpu_s(root: int, *, descendants: bool = True, reaped: bool = True) -> float:
    """CPU seconds (user + system, all threads, ended ones too) of `root` and its live descendants, plus
    what their already reaped children used (cutime + cstime): a child that ends mid-window is not lost.
    descendants=False, reaped=False: `root`'s own CPU only."""
    ticks = 0
    for pid in process_tree(root) if descendants else [root]:
        fields = _stat_fields(pid)
        if fields is not None:
            ticks += sum(int(x) for x in fields[11:15 if reaped else 13])  # utime stime [cutime cstime]
    return ticks / _TICK_S


def thread_cpu_s(pid: int) -> dict[int, float]:
    """CPU seconds of each thread of `pid` (/proc/<pid>/task/<tid>/stat), by thread id."""
    result = {}
    try:
        tids = [int(name) for name in os.listdir(f"/proc/{pid}/task")]
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return result
    for tid in tids:
        try:
            fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
        result[tid] = (int(fields[11]) + int(fields[12])) / _TICK_S
    return result


def percentile_ms(samples_s: list[float], q: float) -> float:
    """The q-th percentile (linear interpolation) of durations in seconds, in ms; NaN if none."""
    if not samples_s:
        return float("nan")
    return float(np.percentile(np.asarray(samples_s, dtype=float) * 1e3, q))


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- TOML -----------------------------------------------------------------------------------------

def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"TOML: {value} is not written by this writer")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON's escapes (\" \\ \n \uXXXX) are TOML's
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"TOML: cannot write {type(value).__name__}")


def dump_toml(table: dict[str, Any], _prefix: str = "") -> str:
    """Scalars, lists of scalars and nested tables (written as [a.b] headers)."""
    lines = [f"{json.dumps(k) if not k.replace('_', '').isalnum() else k} = {_toml_value(v)}"
             for k, v in table.items() if not isinstance(v, dict)]
    text = "\n".join(lines) + ("\n" if lines else "")
    for key, value in table.items():
        if isinstance(value, dict):
            name = f"{_prefix}{key}"
            text += f"\n[{name}]\n" + dump_toml(value, f"{name}.")
    return text


# -- HTTP over asyncio streams --------------------------------------------------------------------

class RawHttp:
    """One keep-alive HTTP/1.1 connection; `request()` → (status, headers (lower-case), body, seconds)."""

    def __init__(self, host: str, port: int, token: str) -> None:
        self.host, self.port, self.token = host, port, token
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> RawHttp:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self.writer is not None:
            self.writer.close()

    async def request(self, method: str, path: str, body: Any = None) -> tuple[int, dict[str, str], bytes, float]:
        assert self.reader is not None and self.writer is not None
        payload = b"" if body is None else json.dumps(body).encode()
        head = (f"{method} {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n"
                f"Authorization: Bearer {self.token}\r\n")
        if body is not None:
            head += f"Content-Type: application/json\r\nContent-Length: {len(payload)}\r\n"
        started = time.perf_counter()
        self.writer.write(head.encode() + b"\r\n" + payload)
        status, headers = parse_head(await self.reader.readuntil(b"\r\n\r\n"))
        if headers.get("transfer-encoding", "").lower() == "chunked":
            data = b""
            while True:
                size = int((await self.reader.readuntil(b"\r\n")).split(b";")[0], 16)
                chunk = await self.reader.readexactly(size + 2)
                if size == 0:
                    break
                data += chunk[:-2]
        else:
            data = await self.reader.readexactly(int(headers.get("content-length", "0")))
        return status, headers, data, time.perf_counter() - started


def parse_head(head: bytes) -> tuple[int, dict[str, str]]:
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        if name:
            headers[name.strip().lower()] = value.strip()
    return status, headers


def server_time_s(headers: dict[str, str]) -> float:
    """The app's own time from its Server-Timing header (server/timing.py), NaN if absent."""
    value = headers.get("server-timing", "")
    try:
        return float(value.split("dur=")[1].split(";")[0].split(",")[0]) / 1e3
    except (IndexError, ValueError):
        return float("nan")


def server_phases_ms(headers: dict[str, str]) -> dict[str, float]:
    """Every `name;dur=ms` of the Server-Timing header (`app` and the steps an endpoint timed)."""
    phases: dict[str, float] = {}
    for entry in headers.get("server-timing", "").split(","):
        name, _, rest = entry.strip().partition(";dur=")
        try:
            phases[name] = float(rest.split(";")[0])
        except ValueError:
            continue
    return phases


@dataclass
class StreamCounter:
    cam: str
    frames: int = 0
    status: int | None = None
    errors: list[str] = field(default_factory=list)


async def read_mjpeg(host: str, port: int, token: str, counter: StreamCounter) -> None:
    """GET /api/v1/cameras/<cam>/stream and count the parts (boundaries) as they arrive."""
    try:
        reader, writer = await asyncio.open_connection(host, port)
    except OSError as error:
        counter.errors.append(f"{type(error).__name__}: {error}")
        return
    try:
        writer.write((f"GET /api/v1/cameras/{counter.cam}/stream HTTP/1.1\r\nHost: {host}:{port}\r\n"
                      f"Authorization: Bearer {token}\r\n\r\n").encode())
        counter.status, _ = parse_head(await reader.readuntil(b"\r\n\r\n"))
        if counter.status != 200:
            counter.errors.append(f"HTTP {counter.status}")
            return
        tail = b""
        keep = len(BOUNDARY) - 1
        while True:
            chunk = await reader.read(1 << 17)
            if not chunk:
                counter.errors.append("the server closed the stream")
                return
            data = tail + chunk
            counter.frames += data.count(BOUNDARY)
            tail = data[-keep:]
    except asyncio.CancelledError:
        raise
    except Exception as error:  # noqa: BLE001 - reported in the figure
        counter.errors.append(f"{type(error).__name__}: {error}")
    finally:
        writer.close()


# -- processes ------------------------------------------------------------------------------------

def mothership_command() -> list[str]:
    """The `mothership` entry point beside this Python (as installed in .venv), else `-m server.cli`."""
    entry = Path(sys.executable).with_name("mothership")
    return [str(entry)] if entry.exists() else [sys.executable, "-m", "server.cli"]


def clean_environment() -> tuple[dict[str, str], list[str]]:
    """This environment without MOTHERSHIP_* settings overrides (MOTHERSHIP_HOME kept): the defaults."""
    env = dict(os.environ)
    dropped = sorted(k for k in env if k.startswith("MOTHERSHIP_") and k != "MOTHERSHIP_HOME")
    for key in dropped:
        del env[key]
    return env, dropped


class Served:
    """A child process in its own session, logging to files; `close()` ends it and its descendants."""

    def __init__(self, args: list[str], *, cwd: Path, log_dir: Path, name: str, env: dict[str, str],
                 stdout_pipe: bool = False) -> None:
        self.name = name
        self.log_dir = log_dir
        self._stderr = open(log_dir / f"{name}.stderr.txt", "wb")  # noqa: SIM115 - closed in close()
        self._stdout = None if stdout_pipe else open(log_dir / f"{name}.stdout.txt", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(args, cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE if stdout_pipe else self._stdout,
                                     stderr=self._stderr, start_new_session=True)
        self.pid = self.proc.pid

    def first_line(self, timeout_s: float) -> str:
        """The first line of stdout (a twin prints its URL there), or RuntimeError."""
        import selectors  # noqa: PLC0415

        assert self.proc.stdout is not None
        with selectors.DefaultSelector() as selector:
            selector.register(self.proc.stdout, selectors.EVENT_READ)
            if not selector.select(timeout_s):
                raise RuntimeError(f"{self.name}: no output in {timeout_s:g} s; {self.log_tail()}")
        line = self.proc.stdout.readline().decode().strip()
        if not line:
            raise RuntimeError(f"{self.name} ended (exit {self.proc.poll()}); {self.log_tail()}")
        return line

    def log_tail(self, chars: int = 600) -> str:
        try:
            self._stderr.flush()
            return "stderr: " + (self.log_dir / f"{self.name}.stderr.txt").read_text(errors="replace")[-chars:]
        except OSError:
            return "no stderr"

    def close(self, timeout_s: float = 20.0) -> None:
        tree = process_tree(self.pid)
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                pass
        for pid in set(tree) | set(process_tree(self.pid)):
            fields = _stat_fields(pid)
            if fields is None or int(fields[3]) != self.pid:
                continue  # gone, or not of the session we started (a reused pid)
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        try:
            os.killpg(self.pid, signal.SIGKILL)  # its session's group: anything started with it
        except (ProcessLookupError, PermissionError):
            pass
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        for handle in (self._stdout, self._stderr, self.proc.stdout):
            if handle is not None:
                handle.close()
