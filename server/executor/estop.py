"""Stop every device at once: robot STOP, linear feed hold, servo quick stop ×4 — in parallel.

The six stop requests go out from six threads of a pool that is started before it is needed
(no thread start-up on the emergency path), so no device's stop waits for another's, and none
waits behind a pending request of the job: each driver's stop path is built for that (the
robot driver writes STOP under its write lock only, the linear driver sends the realtime byte
`!` under its write lock only; an EPOS link is half-duplex, so a quick stop waits at most for
the one exchange on the wire, a few ms).

`StopReport.latency_s` is from the request to the last stop command written: the robot
driver's own stamp right after STOP's bytes were written, the linear driver's return from
writing `!`, and for each servo the return from the quick-stop exchange (its frame is written
before the drive's answer, so this is an upper bound).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

STOP_WAIT_S = 2.0


@dataclass
class StopReport:
    """perf_counter stamps: requested_perf_s, and per device the moment its stop was written."""

    source: str
    requested_perf_s: float
    written_perf_s: dict[str, float] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)

    @property
    def latency_s(self) -> float | None:
        if not self.written_perf_s:
            return None
        return max(self.written_perf_s.values()) - self.requested_perf_s

    @property
    def complete(self) -> bool:
        return not self.errors

    def as_dict(self) -> dict[str, Any]:
        latency = self.latency_s
        return {
            "source": self.source,
            "latency_ms": None if latency is None else round(latency * 1000.0, 3),
            "devices": {name: round((t - self.requested_perf_s) * 1000.0, 3) for name, t in self.written_perf_s.items()},
            "errors": dict(self.errors),
        }


class StopAll:
    """Holds a warm pool of one thread per device; `__call__` stops them all and reports.

    On a virtual clock (simulation in tests and benches) the stops run in the clock's own threads
    instead: the drivers' exchanges wait on that clock, so a pool thread outside it would wait for
    time that only moves when every participant waits. The latency figure is a real-time one, on
    a real-time clock's drivers over ptys (the executor bench's E-stop part)."""

    def __init__(self, lab: Any, waits: Any = None) -> None:
        self.lab = lab
        self.waits = waits
        self._targets: list[tuple[str, Any]] = [("robot", self._stop_robot), ("linear", lab.linear.feed_hold)]
        self._targets += [(getattr(s, "name", f"servo{i + 1}"), s.quick_stop) for i, s in enumerate(lab.servos)]
        self._virtual = bool(getattr(lab.clock, "is_virtual", False)) and waits is not None
        self._pool = None
        if not self._virtual:
            self._pool = ThreadPoolExecutor(max_workers=len(self._targets), thread_name_prefix="estop")
            # warm the pool: every worker thread exists before the first emergency
            barrier = threading.Barrier(len(self._targets) + 1)
            for _ in self._targets:
                self._pool.submit(barrier.wait, 5.0)
            barrier.wait(5.0)

    def _stop_robot(self) -> float:
        robot = self.lab.robot
        before = getattr(robot, "last_stop_written_perf_s", None)
        robot.stop()
        stamp = getattr(robot, "last_stop_written_perf_s", None)
        return stamp if stamp is not None and stamp != before else time.perf_counter()  # wall time: latency

    def __call__(self, source: str, *, requested_perf_s: float | None = None) -> StopReport:
        report = StopReport(source, requested_perf_s if requested_perf_s is not None else time.perf_counter())  # wall time: latency

        def run(name: str, fn: Any) -> None:
            try:
                stamp = fn()
                report.written_perf_s[name] = stamp if isinstance(stamp, float) else time.perf_counter()  # wall time: latency
            except Exception as error:  # noqa: BLE001 - a failing device must not keep the others moving
                report.errors[name] = f"{type(error).__name__}: {error}"

        if self._virtual:
            threads = [self.waits.start_thread(run, name=f"estop-{name}", args=(name, fn)) for name, fn in self._targets]
            deadline = self.waits.deadline(STOP_WAIT_S)
            for thread, (name, _) in zip(threads, self._targets):
                self.waits.join(thread, self.waits.left(deadline))
                if thread.is_alive():
                    report.errors.setdefault(name, f"no answer to the stop within {STOP_WAIT_S:g} s")
            return report
        futures = [self._pool.submit(run, name, fn) for name, fn in self._targets]
        done, pending = wait(futures, timeout=STOP_WAIT_S)
        for future, (name, _) in zip(futures, self._targets):
            if future in pending:
                report.errors.setdefault(name, f"no answer to the stop within {STOP_WAIT_S:g} s")
        return report

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)


__all__ = ["StopAll", "StopReport"]
