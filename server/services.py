"""What the routers share: the lab, the database, the camera hub, the event bus, the recorder,
the executor, the latest selection and the cow in the stall — built in the app's lifespan.

Routers stay thin: they validate the request (pydantic), call one method here, and shape the
answer. Everything a client sends is checked here or in core before it reaches a device; a
`BadInput` becomes a 422 naming the field.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from contextlib import nullcontext
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from server.audit import AuditLog
from server.auth import TokenStore
from server.camera_hub import SIDES, CameraHub, FrameNotBufferedError
from server.control import Control
from server.events import EventBus, as_plain, jsonable
from server.executor.latch import EstopLatch
from server.rate_limit import FailureLimit
from server.recording import Recorder
from server.settings import Settings
from server.timing import Phases
from server.storage.cows import CowRecords
from server.storage.database import Database

__all__ = ["BadInput", "Services", "StateMonitor", "NoExecutorError"]

log = logging.getLogger(__name__)


class BadInput(ValueError):
    """A request the server refuses (422): `field` names what is wrong, `message` says how."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


class NoExecutorError(RuntimeError):
    """The job executor is not available in this build (503)."""


def _pixels_json(pixels: np.ndarray) -> list[list[float] | None]:
    """A selection's (4, 2) pixels for its JSON: null for a NaN row (not visible, as it was sent)."""
    return [None if np.isnan(p).all() else np.round(p, 4).tolist() for p in pixels]


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@dataclass
class Services:
    settings: Settings
    lab: Any
    db: Database
    tokens: TokenStore
    cows: CowRecords
    recorder: Recorder
    hub: CameraHub
    bus: EventBus
    executor: Any = None
    scene3d: Any = None
    monitor: StateMonitor | None = None
    devices: Any = None                       # server.devices.DeviceSupervisor: each device's state and reconnects
    admin_token_path: Path | None = None
    version: str = "0"
    bringup: dict[str, Any] = field(default_factory=lambda: {"state": "not needed"})
    cow_tag: str | None = None
    selection: dict[str, Any] | None = None   # the JSON of the latest selection
    selection_result: Any = None              # its SelectionResult (the executor's input)
    faults: deque = field(default_factory=lambda: deque(maxlen=50))
    # the one E-stop latch (server/executor/latch.py), shared with the executor (the app gives it this one)
    estop_latch: EstopLatch = field(default_factory=EstopLatch)
    tracker: Any = None                       # server.teat_tracking.ConsoleTracker (made on first use)
    live: Any = None                          # server.live_tracking.LiveTracking: the tips in every new pair
    platform: Any = None                      # drivers.platform.PlatformModel on a rotary parlour, else None
    cow_hock_width_mm: float | None = None    # the cow in the stall's width at the hocks, if her record has it
    waiting_job_id: str | None = None         # a job retrieving ahead: the next usable selection's teats go to it
    # automatic apply (server/routers/auto_apply.py): off at every start until an operator switches it on
    auto_apply: dict[str, Any] = field(default_factory=lambda: {"enabled": False, "min_score": 0.9,
                                                                "changed_by": None, "changed_at": None})
    # access (issue 18): who holds control of the robot, the audit log, the sign-in limit per client
    control: Control = field(default_factory=Control)
    audit: AuditLog | None = None             # made from db and the recorder's session if not given
    signin_limit: FailureLimit | None = None  # made from the settings if not given
    # after a crash (issue 18): interrupted jobs and their recovery (server/crash_recovery.py), the sim's kept state
    recovery: Any = None
    sim_state: Any = None                     # drivers.sim.physical_state.SimStateKeeper in simulation
    _lock: threading.RLock = field(default_factory=threading.RLock)

    def __post_init__(self) -> None:
        if self.audit is None:
            self.audit = AuditLog(self.db, session_id=getattr(self.recorder, "session_id", None))
        if self.signin_limit is None:
            self.signin_limit = FailureLimit(self.settings.signin_max_failures, self.settings.signin_window_s)

    @property
    def is_sim(self) -> bool:
        return getattr(self.lab, "world", None) is not None and self.lab.mode == "sim"

    # -- faults and events ------------------------------------------------------------------------

    def fault(self, source: str, message: str, **extra: Any) -> None:
        entry = {"at": _now_iso(), "source": source, "message": message, **extra}
        self.faults.append(entry)
        try:
            self.recorder.record("fault", entry)
        except Exception:  # noqa: BLE001 - recording a fault must never raise into the caller
            log.exception("could not record a fault")
        self.bus.publish("fault", entry)

    def _track(self, result: Any, tag: str | None, time_s: float) -> dict[str, Any] | None:
        """Feed the selection to the console's teat tracker (a new cow starts it again)."""
        from server.teat_tracking import ConsoleTracker

        with self._lock:
            if self.tracker is None:
                self.tracker = ConsoleTracker()
            tracker = self.tracker
        if tracker.cow_tag != tag:
            tracker.restart(tag)
        try:
            # the final estimates (a repaired teat where her pattern puts it, not the wrong pick)
            return jsonable(tracker.update(np.asarray([t.robot_mm for t in result.estimates]),
                                           np.asarray([t.covariance_robot_mm2 for t in result.estimates]),
                                           float(time_s)))
        except ValueError as error:  # a degenerate measurement must not fail the selection itself
            log.warning("teat tracker refused the selection: %s", error)
            return None

    def on_plan(self, plan: Any, kind: str) -> None:
        """The executor starts running `plan` (its thread): the 3D view draws the planned toolplate path."""
        if self.scene3d is not None:
            self.scene3d.set_plan(plan)

    def on_executor_event(self, event: Any) -> None:
        """The executor's callback (its thread): record at once, then fan out."""
        data = jsonable(event if isinstance(event, dict) else getattr(event, "__dict__", {"event": str(event)}))
        kind = str(data.get("type") or data.get("kind") or "job")
        _check_executor_event(kind, data)
        job_id = data.get("job_id")
        if kind == "state":  # the job's state changed; the monitor's state messages carry it
            self.monitor_nudge()
        # the record's kind, for the export: steps are the device commands, the teats event carries the plan
        record_kind = {"step_started": "command", "step_done": "command", "teats": "plan", "job_finished": "outcome",
                       "fault": "fault", "estop": "estop"}.get(kind, "job")
        try:
            self.recorder.record(record_kind, data, job_id=None if job_id is None else str(job_id))
        except Exception:  # noqa: BLE001
            log.exception("could not record an executor event")
        if record_kind == "fault":
            self.faults.append({"at": _now_iso(), "source": "executor", "message": str(data.get("message", data))})
        self.bus.publish(record_kind if record_kind in ("fault", "estop") else "job", data, plain=True)

    def monitor_nudge(self) -> None:
        if self.monitor is not None:
            self.monitor.nudge()

    # -- cameras ----------------------------------------------------------------------------------

    def camera(self, cam: str) -> str:
        if cam not in SIDES:
            raise BadInput("cam", f"unknown camera {cam!r}; the cameras are 'left' and 'right'")
        return cam

    def frame_pair(self, frame_id: int | None):
        try:
            return self.hub.get(frame_id)
        except FrameNotBufferedError as error:
            raise BadInput("frame_id", str(error).removeprefix("frame_id: ")) from None

    def rig(self) -> Any:
        """The active calibration, or BadInput saying there is none (the console started without one)."""
        rig = self.lab.rig
        if rig is None:
            raise BadInput("calibration", f"no active calibration ({getattr(self.lab, 'calibration_error', None)}): "
                                          "make one on the calibration page and activate it first")
        return rig

    def camera_size(self, cam: str) -> tuple[int, int]:
        rig = self.rig()
        model = rig.left if cam == "left" else rig.right
        return int(model.width_px), int(model.height_px)

    def check_pixel(self, field_name: str, cam: str, u: float, v: float) -> None:
        width, height = self.camera_size(cam)
        if not (np.isfinite(u) and np.isfinite(v)):
            raise BadInput(field_name, "pixel must be finite numbers")
        if not (0.0 <= u <= width - 1 and 0.0 <= v <= height - 1):
            raise BadInput(field_name, f"pixel ({u:.2f}, {v:.2f}) is outside the {width}×{height} {cam} image "
                                       f"(0 ≤ u ≤ {width - 1}, 0 ≤ v ≤ {height - 1})")

    def epipolar(self, cam: str, u: float, v: float) -> dict[str, Any]:
        self.camera(cam)
        self.check_pixel("u", cam, u, v)
        pixel = np.array([u, v], dtype=np.float64)
        rig = self.rig()
        if cam == "left":
            points, other = rig.epipolar_line_right(pixel), "right"
        else:
            points, other = rig.epipolar_line_left(pixel), "left"
        return {"cam": cam, "other": other, "pixel": [u, v], "points": np.round(points, 2).tolist()}

    # -- selection --------------------------------------------------------------------------------

    def select(self, frame_id: int, left: list[list[float] | None], right: list[list[float] | None], *, snap: bool,
               sigma_px: float | None, actor: str | None, phases: Phases | None = None) -> dict[str, Any]:
        """A None in place of a pixel: that teat is not visible in that image (a NaN row for the
        estimation, which places it from the cow's stored pattern). `phases` collects the time of
        each step for the response's Server-Timing header."""
        phases = phases or Phases()
        started = time.perf_counter()
        with self.live.held() if self.live is not None else nullcontext():
            body = self._select(frame_id, left, right, snap=snap, sigma_px=sigma_px, actor=actor, phases=phases)
        phases.ms["select"] = (time.perf_counter() - started) * 1e3
        return body

    def _select(self, frame_id: int, left: list[list[float] | None], right: list[list[float] | None], *,
                snap: bool, sigma_px: float | None, actor: str | None, phases: Phases) -> dict[str, Any]:
        from server.estimation import selection_to_json
        from server.selection_compute import compute_selection, image_windows

        pair = self.frame_pair(frame_id)
        raw = {side: np.array([[np.nan, np.nan] if p is None else p for p in pixels], dtype=np.float64).reshape(-1, 2)
               for side, pixels in (("left", left), ("right", right))}
        for side in SIDES:
            for index, (u, v) in enumerate(raw[side]):
                if np.isnan(u) and np.isnan(v):
                    continue  # not visible in this image
                self.check_pixel(f"{side}[{index}]", side, float(u), float(v))
        for index, (row_left, row_right) in enumerate(zip(raw["left"], raw["right"])):
            if np.isnan(row_left).all() and np.isnan(row_right).all():
                raise BadInput(f"left[{index}]", f"teat {index + 1} is null (not visible) here and in "
                                                 f"right[{index}]: a teat seen in neither image cannot be placed; "
                                                 "click it in at least one")
        windows = None
        if snap:
            windows = {side: image_windows(pair.frame(side).image, raw[side], self.settings.snap_radius_px)
                       for side in SIDES}
        cow_pattern = None
        with self._lock:
            tag = self.cow_tag
        if tag is not None:
            with phases("pattern"):
                record = self.cows.get(tag)
            cow_pattern = None if record is None else record.pattern
        kwargs = dict(snap_radius_px=self.settings.snap_radius_px, method=self.settings.selection_method,
                      sigma_px=sigma_px or self.settings.sigma_px, cow_pattern=cow_pattern,
                      clearance_mm=self.settings.clearance_mm, frame_id=pair.frame_id)
        try:
            with phases("estimate"):
                result, used, snaps = compute_selection(self.lab.rig, self.lab.effector, raw, windows, **kwargs)
        except ValueError as error:
            text = str(error)
            field_name, _, message = text.partition(": ")
            # The estimation's core names its inputs pixels_left / pixels_right: this API's are left / right.
            field_name = field_name.replace("pixels_left", "left").replace("pixels_right", "right")
            raise BadInput(field_name if message else "selection", message or text) from None
        with phases("json"):
            body = selection_to_json(result)
        body["cow"] = tag
        body["snap"] = bool(snap)
        body["pixels"] = {
            side: {"raw": _pixels_json(raw[side]), "used": _pixels_json(used[side]), "snap": snaps[side]}
            for side in SIDES
        }
        body["timestamp_s"] = pair.left.timestamp_s
        with phases("json"):
            body = as_plain(body)
        with phases("record"):
            body["selection_id"] = self.recorder.record("selection", body, frame_id=pair.frame_id, actor=actor,
                                                        plain=True)
        with phases("track"):
            body["tracked"] = self._track(result, tag, pair.left.timestamp_s)
        if self.live is not None:
            try:  # from now on the tips are measured again in every new pair (server/live_tracking.py)
                with phases("follow"):
                    self.live.follow(result.tips_robot_mm, [t.covariance_robot_mm2 for t in result.estimates],
                                     float(pair.left.timestamp_s), pair.frame_id, tag)
            except ValueError as error:
                self.live.stop_following(f"cannot track this selection: {error}")
        with self._lock:
            self.selection, self.selection_result = body, result
        self.monitor_nudge()  # the state is a per-tick snapshot: the next one carries the new tracker state
        if self.waiting_job_id is not None and body.get("usable"):
            with phases("job"):
                body["job"] = self._hand_to_waiting_job(result, float(pair.left.timestamp_s))
        with phases("publish"):
            self.bus.publish("selection", body, plain=True)
        if self.scene3d is not None:
            try:  # drawn on the scene's own thread: the request does not wait for viser
                self.scene3d.post_teat_estimates(np.asarray([t.robot_mm for t in result.estimates]),
                                                 [t.covariance_robot_mm2 for t in result.estimates])
            except Exception:  # noqa: BLE001 - the 3D view must never break a selection
                log.exception("scene3d could not draw the estimates")
        return body

    def _hand_to_waiting_job(self, result: Any, observed_at_s: float) -> dict[str, Any]:
        """A usable selection's tips to the job retrieving ahead (POST /apply wait_for_selection): its
        application is planned now. What happened is in the selection's answer (`job`): accepted, or
        refused with the reasons (the job keeps waiting, so the operator can select again)."""
        from server.executor.errors import JobNotFoundError, JobStateError, NoValidPlanError  # noqa: PLC0415
        from server.stall_prediction import PlatformUnreadable, platform_json, stall_prediction  # noqa: PLC0415

        job_id = self.waiting_job_id
        tips = np.asarray(result.tips_robot_mm, float)
        try:
            predict = stall_prediction(self, tips, observed_at_s)
            self.executor.provide_teats(job_id, tips, predict_tips_at=predict, observed_at_s=observed_at_s)
        except (JobNotFoundError, JobStateError) as error:
            with self._lock:
                self.waiting_job_id = None
            return {"job_id": job_id, "accepted": False, "reasons": [f"the job no longer takes teats: {error}"]}
        except NoValidPlanError as error:
            return {"job_id": job_id, "accepted": False, "reasons": list(error.reasons)}
        except PlatformUnreadable as error:
            return {"job_id": job_id, "accepted": False, "reasons": [str(error)]}
        with self._lock:
            self.waiting_job_id = None
        self.recorder.record("job", {"event": "teats_given", "platform": platform_json(predict)}, job_id=str(job_id))
        return {"job_id": job_id, "accepted": True, "platform": platform_json(predict)}

    def draw_tracked_tips(self, tracking: dict[str, Any]) -> None:
        """The live tracker's newest estimate (its `as_json()`) into the 3D view: each tip with its 1σ."""
        if self.scene3d is None or not tracking.get("following") or tracking.get("tips_mm") is None:
            return
        try:
            self.scene3d.post_teat_estimates(np.asarray(tracking["tips_mm"], float),
                                             [np.asarray(s, float) for s in tracking["sigma_mm"]])
        except Exception:  # noqa: BLE001 - the 3D view must never stop the tracker
            log.exception("scene3d could not draw the tracked tips")

    # -- e-stop -----------------------------------------------------------------------------------

    def estop(self, source: str) -> dict[str, Any]:
        """Stop everything now. Works with or without the executor; never raises to the client."""
        stopped: list[str] = []
        errors: list[str] = []
        if self.executor is not None:
            try:
                self.executor.estop(source)
                stopped.append("executor")
            except Exception as error:  # noqa: BLE001 - fall through to the drivers
                errors.append(f"executor: {error}")
        if self.executor is None or errors:
            for name, action in (("robot", lambda: self.lab.robot.stop()),
                                 ("linear", lambda: self.lab.linear.feed_hold()),
                                 *((f"servo_{i + 1}", (lambda s=s: s.quick_stop())) for i, s in enumerate(self.lab.servos))):
                try:
                    action()
                    stopped.append(name)
                except Exception as error:  # noqa: BLE001 - stop the others anyway
                    errors.append(f"{name}: {error}")
        self.estop_latch.latch(source)  # the executor's estop latched this same object already, if it ran
        entry = {"latched": True, "source": source, "at": _now_iso(), "latched_by": self.estop_latch.source,
                 "stopped": stopped, "errors": errors}
        self.last_estop_press = (source, entry["at"])  # the latest press (the latch keeps who latched it first)
        try:
            self.recorder.record("estop", entry, actor=source)
        finally:
            self.bus.publish("estop", entry)
            self.monitor_nudge()  # the next state (GET /state, /ws) carries the latch now, not a tick later
        return entry

    def reset(self, actor: str) -> dict[str, Any]:
        errors: list[str] = []
        if self.executor is not None:
            self.executor.reset()  # may raise (e.g. a job still running) → the router says why; clears the latch
        else:
            for name, action in (("robot", lambda: self.lab.robot.reset()),
                                 ("linear", lambda: self.lab.linear.resume()),
                                 *((f"servo_{i + 1}", (lambda s=s: s.fault_reset())) for i, s in enumerate(self.lab.servos))):
                try:
                    action()
                except Exception as error:  # noqa: BLE001
                    errors.append(f"{name}: {error}")
            self.estop_latch.clear()  # (with an executor its reset cleared it: clearing again could drop a new stop)
        entry = {"by": actor, "at": _now_iso(), "errors": errors}
        self.recorder.record("reset", entry, actor=actor)
        self.bus.publish("reset", entry)
        self.monitor_nudge()
        return entry

    def estop_state(self, executor_state: dict[str, Any] | None = None) -> dict[str, Any]:
        """{latched, source and at (the latest E-stop press while latched), latched_by (who latched it first),
        last_stop (the executor's report)}."""
        latch = self.estop_latch
        first, at = latch.source, latch.at_wall_s
        state = {"latched": first is not None, "source": first, "latched_by": first,
                 "at": None if at is None else datetime.fromtimestamp(at, UTC).isoformat(timespec="milliseconds")}
        pressed = getattr(self, "last_estop_press", None)
        if first is not None and pressed is not None and (state["at"] is None or pressed[1] >= state["at"]):
            state["source"], state["at"] = pressed  # pressed again while latched: that press is the one shown
        if self.executor is not None:
            try:
                executor = executor_state if isinstance(executor_state, dict) else self.executor.state()
                state["last_stop"] = executor.get("estop")
            except Exception:  # noqa: BLE001
                pass
        return state


def _check_executor_event(kind: str, data: dict[str, Any]) -> None:
    """The boundary with the executor: its event against its definition (server/schemas.py
    `ExecutorEvent`). A mismatch is logged, once per kind, and the event still goes out as it came:
    what the executor says is never dropped."""
    from pydantic import ValidationError  # noqa: PLC0415

    from server.schemas import EXECUTOR_EVENT  # noqa: PLC0415

    try:
        EXECUTOR_EVENT.validate_python(data)
    except ValidationError as error:
        if kind not in _MISMATCHED_EVENTS:
            _MISMATCHED_EVENTS.add(kind)
            log.warning("executor event %r does not match its definition in server/schemas.py: %s", kind, error)


_MISMATCHED_EVENTS: set[str] = set()


class StateMonitor:
    """The console's view of the devices, kept fresh by two threads:

    - the sampler reads the drivers (robot pose, linear axes, servos, I/O: serial round trips) as
      often as `state_hz` allows — under load one sample can take longer than a tick;
    - the publisher composes a snapshot (every 1/`job_state_hz` s while a job runs, at the device
      sampling rate at rest, and at once on `nudge`) from the latest device sample plus
      what is known in memory (the executor's job and latch, the cups, faults, cameras), keeps it for
      GET /state (no request waits on a device) and sends it on the WebSocket at `job_state_hz`
      (≥ 10 Hz) while a job runs and at `idle_state_hz` otherwise. `devices_age_s` says how old the
      device part is.
    """

    def __init__(self, services: Services) -> None:
        self.services = services
        self._devices: dict[str, Any] = {}
        self._devices_at = 0.0
        self._snapshot: dict[str, Any] = {"t_s": None, "sampled": False}
        self._snapshot_json: bytes | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self.samples = 0
        self.published = 0
        self.sample_time_s = 0.0

    def start(self) -> None:
        self._sample_devices()
        self.compose()
        for name, target in (("state-sampler", self._sample_loop), ("state-publisher", self._publish_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(5.0)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return self._snapshot

    def snapshot_json(self) -> bytes:
        with self._lock:
            data = self._snapshot_json
        if data is None:
            data = json.dumps(self.snapshot(), allow_nan=False).encode()
        return data

    def nudge(self) -> None:
        """Publish now (a job started or changed state) instead of at the next tick."""
        self._wake.set()

    def _running(self) -> bool:
        job = self.snapshot().get("job")
        return bool(job and job.get("running"))

    def rates_hz(self, running: bool | None = None) -> tuple[float, float]:
        """(device sampling, WebSocket state) rates for what is happening: a job running polls the devices
        and publishes at job_state_hz; at rest the devices are read at state_hz and the state is sent at
        idle_state_hz (and at once on a change: `nudge`)."""
        settings = self.services.settings
        running = self._running() if running is None else running
        if running:
            return settings.job_state_hz, settings.job_state_hz
        return settings.state_hz, settings.idle_state_hz

    def _sample_loop(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            self._sample_devices()
            rate, _ = self.rates_hz()
            self._stop.wait(max(0.0, 1.0 / rate - (time.monotonic() - started)))

    def _publish_loop(self) -> None:
        settings = self.services.settings
        last_published = 0.0
        next_tick = time.monotonic()
        while not self._stop.is_set():
            started = time.monotonic()
            snapshot = self.compose()
            running = bool(snapshot.get("job") and snapshot["job"].get("running"))
            period = 1.0 / self.rates_hz(running)[1]
            if started - last_published >= period * 0.9 or self._wake.is_set():
                self._wake.clear()
                self.services.bus.publish("state", snapshot, keep=False, plain=True)
                self.published += 1
                last_published = started
                if self.services.scene3d is not None:
                    try:
                        self.services.scene3d.update(snapshot)  # the sample just taken: no second device read
                    except Exception:  # noqa: BLE001
                        log.exception("scene3d update failed")
            # At rest compose as often as the devices are read (nothing newer to show between; each
            # snapshot is a few hundred objects for the collector), while a job runs at its rate. Absolute
            # ticks: a slow compose delays one message, not the whole rate.
            tick_s = 1.0 / (settings.job_state_hz if running else max(self.rates_hz(False)))
            next_tick += tick_s
            now = time.monotonic()
            if next_tick < now - tick_s:
                next_tick = now  # far behind (a stall): start again from now
            self._wake.wait(max(0.0, next_tick - now))

    def sample(self) -> dict[str, Any]:
        """Read the devices now and compose (tests, start-up)."""
        self._sample_devices()
        return self.compose()

    def _seen(self, device: str, error: BaseException | None) -> None:
        """Tell the device supervisor (server/devices.py) how a read went: it keeps each device's state."""
        supervisor = self.services.devices
        if supervisor is not None:
            supervisor.observe(device, error)

    def _sample_devices(self) -> None:
        started = time.perf_counter()
        lab = self.services.lab
        state: dict[str, Any] = {}
        robot: dict[str, Any] = {}
        try:
            T = np.asarray(lab.robot.pose(), dtype=np.float64)
            robot = {"T_robot_flange": np.round(T, 4).tolist(), "xyz_mm": np.round(T[:3, 3], 3).tolist(),
                     "moving": bool(lab.robot.is_moving)}
            self._seen("robot", None)
        except Exception as error:  # noqa: BLE001 - a silent device is reported, not fatal
            robot = {"error": str(error)}
            self._seen("robot", error)
        state["robot"] = robot
        effector: dict[str, Any] = {}
        try:
            effector["linear_mm"] = np.round(np.asarray(lab.linear.positions_mm(), dtype=float), 3).tolist()
            self._seen("linear", None)
        except Exception as error:  # noqa: BLE001
            effector["linear_error"] = str(error)
            self._seen("linear", error)
        angles, servo_errors = [], []
        for index, servo in enumerate(lab.servos):  # each on its own: one silent servo names itself
            try:
                angles.append(round(float(servo.angle_rad()), 5))
                self._seen(f"servo_{index + 1}", None)
            except Exception as error:  # noqa: BLE001
                servo_errors.append(str(error))
                self._seen(f"servo_{index + 1}", error)
        if servo_errors:
            effector["servo_error"] = servo_errors[0]
        else:
            effector["servo_rad"] = angles
        if "linear_mm" in effector and "servo_rad" in effector:
            try:
                from core.effector import joints_from_actuators

                x_L, theta = joints_from_actuators(lab.effector, effector["linear_mm"], effector["servo_rad"])
                effector["x_L_mm"] = np.round(x_L, 3).tolist()
                effector["theta_rad"] = np.round(theta, 5).tolist()
            except Exception as error:  # noqa: BLE001
                effector["joints_error"] = str(error)
        state["effector"] = effector
        try:
            state["vacuum"] = dict(lab.io.outputs())
            state["inputs"] = dict(lab.io.inputs())
        except Exception as error:  # noqa: BLE001
            state["vacuum"] = {"error": str(error)}
        with self._lock:
            self._devices = jsonable(state)
            self._devices_at = time.monotonic()
        self.samples += 1
        self.sample_time_s = time.perf_counter() - started

    def compose(self) -> dict[str, Any]:
        s = self.services
        lab = s.lab
        with self._lock:
            devices, devices_at = self._devices, self._devices_at
        state: dict[str, Any] = {"mode": lab.mode, "t_s": round(float(lab.clock.now_s()), 4), "at": _now_iso(),
                                 **devices, "devices_age_s": round(time.monotonic() - devices_at, 3),
                                 "devices_sample_s": round(self.sample_time_s, 4)}
        cups: list[dict[str, Any]] = []
        world = getattr(lab, "world", None)
        if world is not None:
            try:
                for report in world.state().cups:
                    cups.append({"cup": report.index + 1, "state": str(getattr(report.state, "value", report.state)),
                                 "opening_mm": [round(float(x), 3) for x in report.opening_mm],
                                 "teat": None if report.teat is None else int(report.teat) + 1,
                                 "engaged": bool(report.engaged)})
            except Exception as error:  # noqa: BLE001
                cups = [{"error": str(error)}]
        state["cups"] = cups
        job = None
        executor_state = None
        if s.executor is not None:
            try:
                executor_state = jsonable(s.executor.state() if callable(getattr(s.executor, "state", None)) else {})
                state["executor"] = executor_state
                if isinstance(executor_state, dict):
                    if executor_state.get("job_id"):
                        job = {"job_id": executor_state["job_id"], "state": executor_state.get("job_state"),
                               "running": bool(executor_state.get("busy"))}
                        try:
                            job.update(jsonable(s.executor.job(executor_state["job_id"])))
                            job["running"] = bool(executor_state.get("busy"))
                        except Exception:  # noqa: BLE001
                            pass
                    if executor_state.get("cups") and not cups:
                        state["cups"] = executor_state["cups"]
            except Exception as error:  # noqa: BLE001
                state["executor"] = {"error": str(error)}
        state["job"] = job
        sample_hz, publish_hz = self.rates_hz(bool(job and job.get("running")))
        state["monitor"] = {"sample_hz": sample_hz, "publish_hz": publish_hz, "device_samples": self.samples,
                            "published": self.published}
        state["faults"] = list(s.faults)[-10:]
        state["estop"] = s.estop_state(executor_state)
        state["cow"] = s.cow_tag
        state["control"] = s.control.as_json()  # who holds control of the robot (server/control.py)
        state["tracker"] = s.tracker.as_json() if s.tracker is not None else None
        state["tracking"] = s.live.as_json() if s.live is not None else None
        state["platform"] = s.platform.as_json() if s.platform is not None else {"kind": "static"}
        state["bringup"] = {k: v for k, v in s.bringup.items() if k != "result"}
        if s.devices is not None:
            state["devices"] = s.devices.as_json()
        state["calibration"] = {"active": lab.rig is not None, "error": getattr(lab, "calibration_error", None),
                                "T_robot_camera": lab.rig is not None and lab.rig.T_robot_camera is not None,
                                "stale": bool(getattr(s, "calibration_stale", False))}
        from server.readiness import apply_blockers  # noqa: PLC0415

        state["apply_blockers"] = [reason.as_json() for reason in apply_blockers(s)]
        if s.recovery is not None:
            state["recovery"] = s.recovery.as_json()
        frozen = s.hub.frozen
        latest = s.hub.peek_latest()  # the state sample must not keep the cameras busy
        state["cameras"] = {"frozen": frozen is not None, "frozen_frame_id": None if frozen is None else frozen.frame_id,
                            "latest_frame_id": None if latest is None else latest.frame_id,
                            "fps": round(s.hub.fps(), 2), "idle": bool(s.hub.idle)}
        state = jsonable(state)
        encoded = json.dumps(state, allow_nan=False).encode()
        with self._lock:
            self._snapshot, self._snapshot_json = state, encoded
        return state
