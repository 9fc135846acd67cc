"""The bring-up checklist (issue 19 item 3): what stands between a fresh console and its first Apply,
as five steps in the order an operator does them — devices connected → axes homed → stereo
calibration → camera→robot transform → ready — each with its state, a sentence saying why, and the
link or button that does it. GET /api/v1/setup answers it; web/setup.html shows it.

One source of truth: the steps are read from what the console already knows — the device
supervisor (server/devices.py), `services.bringup` (server/device_watch.py), the active calibration
and its stale flag (server/calibration_service.py) — and the rules of what stops Apply stay in
server/readiness.py: the homing, calibration and transform steps say what Apply would refuse for
in `apply_blockers`' own words, the devices step lists the supervisor's statuses that readiness
reads (plus faulted devices, which do not stop Apply but want a look), and "ready" is done exactly
when `apply_blockers` is empty.

A step's state is one of
- done: nothing to do;
- todo: the operator has something to do (the actions say what);
- failed: it was tried and did not work (the why says what went wrong, the actions how to retry);
- waiting: it cannot start before an earlier step is done (or it starts by itself when it is);
- running: under way (homing).
`skipped` is the homing step of a console that does not home (no executor, or `bring_up = false`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.devices import CONNECTED, DEVICE_NAMES, DISCONNECTED, FAULTED
from server.readiness import Blocker, apply_blockers

__all__ = ["Step", "setup_steps", "DONE", "TODO", "FAILED", "WAITING", "RUNNING", "SKIPPED"]

DONE, TODO, FAILED, WAITING, RUNNING, SKIPPED = "done", "todo", "failed", "waiting", "running", "skipped"
API = "/api/v1"
CALIBRATION_PAGE = "calibration.html"


@dataclass
class Step:
    id: str
    title: str
    state: str
    why: str
    actions: list[dict[str, Any]] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {"id": self.id, "title": self.title, "state": self.state, "why": self.why, "actions": self.actions}


def _link(label: str, href: str) -> dict[str, Any]:
    return {"kind": "link", "label": label, "href": href}


def _button(label: str, path: str, *, role: str = "operator") -> dict[str, Any]:
    """A POST the page sends when the button is pressed (`role`: the least role the server accepts)."""
    return {"kind": "post", "label": label, "method": "POST", "path": f"{API}{path}", "role": role}


def _messages(blockers: list[Blocker], *codes: str) -> list[str]:
    return [blocker.message for blocker in blockers if blocker.code in codes]


def setup_steps(services: Any) -> dict[str, Any]:
    """The checklist as GET /api/v1/setup answers it: {ready, steps: [...], apply_blockers: [...]}."""
    blockers = apply_blockers(services)
    steps = [_devices(services), _homed(services, blockers), _stereo(services, blockers),
             _transform(services, blockers), _ready(services, blockers)]
    return {"ready": not blockers, "steps": [step.as_json() for step in steps],
            "apply_blockers": [blocker.as_json() for blocker in blockers]}


def _devices(services: Any) -> Step:
    title = "Devices connected"
    supervisor = getattr(services, "devices", None)
    if supervisor is None:
        return Step("devices", title, WAITING, "device supervision is not running yet (the console is starting)")
    devices = supervisor.as_json()
    down = {name: d for name, d in devices.items() if d["state"] != CONNECTED}
    if not down:
        return Step("devices", title, DONE, f"every device answers: {', '.join(DEVICE_NAMES)}")
    sentences, actions = [], []
    for name, d in down.items():
        if d["state"] == DISCONNECTED:
            retry_s = d.get("retry_in_s")
            retry = "" if retry_s is None else (" (tried again by itself now)" if retry_s < 1 else
                                                f" (tried again by itself in {retry_s:.0f} s)")
            sentences.append(f"{name} is disconnected ({d['port']}): {d['error']}; fix: {d['fix']}{retry}")
        else:  # faulted: connected, but its reads fail
            sentences.append(f"{name} is {FAULTED} ({d['port']}): {d['error']}; fix: {d['fix']}")
        actions.append(_button(f"Reconnect {name}", f"/devices/{name}/reconnect") | {"device": name})
    state = FAILED if any(d["state"] == DISCONNECTED and d.get("attempts") for d in down.values()) else TODO
    return Step("devices", title, state, "; ".join(sentences), actions)


def _homed(services: Any, blockers: list[Blocker]) -> Step:
    title = "Axes homed"
    home = _button("Home axes", "/bringup")
    bringup = getattr(services, "bringup", {}) or {}
    state = bringup.get("state")
    said = " ".join(_messages(blockers, "not_homed", "bringing_up"))
    if state == "done":
        attempts = bringup.get("attempts", 1)
        return Step("homed", title, DONE, f"servos and linear axes homed, robot at neutral "
                                          f"({attempts} attempt{'s' if attempts != 1 else ''})", [home])
    if state == "running":
        attempt = bringup.get("attempt")
        again = f" (attempt {attempt + 1} after: {bringup.get('error')})" if attempt else ""
        return Step("homed", title, RUNNING,
                    f"homing now: reset, every axis to its home sensor, robot to neutral{again}")
    if state == "waiting":
        return Step("homed", title, WAITING, said or str(bringup.get("error") or "waiting for the motion devices"))
    if state in ("failed", "needed"):
        why = said or f"homing {state}: {bringup.get('error')}"
        actions = [home]
        estop = services.estop_state() if hasattr(services, "estop_state") else {}
        if estop.get("latched"):  # a job that faulted latches it; homing is refused until Reset
            why += f"; the E-stop is latched ({estop.get('source')}): Reset it first, then Home axes"
            actions = [_button("Reset", "/reset"), home]
        return Step("homed", title, FAILED if state == "failed" else TODO, why, actions)
    # "not needed": this console does not home (no executor, or Settings.bring_up is off)
    return Step("homed", title, SKIPPED, "this console does not home the axes (no job executor, or bring_up is off "
                                         "in its settings): nothing to do")


def _calibration(services: Any) -> Any:
    """The console's calibration workflow if it runs (the app's lifespan makes it), else None."""
    return getattr(services, "calibration", None)


def _stereo(services: Any, blockers: list[Blocker]) -> Step:
    title = "Stereo calibration"
    page = _link("Calibration page", f"{CALIBRATION_PAGE}#run-panel")
    missing = _messages(blockers, "no_calibration")
    if missing:
        return Step("stereo", title, TODO, " ".join(missing), [page])
    rig = services.lab.rig
    workflow = _calibration(services)
    name = getattr(workflow, "active_name", None) or "the configured one"
    words = (f"active: {name}, {rig.left.width_px}×{rig.left.height_px} px per camera, "
             f"baseline {rig.baseline_mm:.1f} mm")
    restore_error = getattr(workflow, "restore_error", None)
    if restore_error:  # the configured rig is in use; the transform step says it is stale
        words += f" ({restore_error}; the configured calibration is in use)"
    return Step("stereo", title, DONE, words, [page])


def _transform(services: Any, blockers: list[Blocker]) -> Step:
    title = "Camera → robot transform"
    page = _link("Camera → robot procedure", f"{CALIBRATION_PAGE}#refit-panel")
    if _messages(blockers, "no_calibration"):
        return Step("transform", title, WAITING, "needs a stereo calibration first: the transform is fitted in the "
                                                 "active calibration's camera frame", [page])
    todo = _messages(blockers, "no_transform", "stale_transform")
    if todo:
        return Step("transform", title, TODO, " ".join(todo), [page])
    T_robot_camera = np.asarray(services.lab.rig.T_robot_camera, dtype=float)
    where = ", ".join(f"{x:.0f}" for x in T_robot_camera[:3, 3])
    return Step("transform", title, DONE, f"T_robot_camera is current: the left camera at [{where}] mm in the "
                                          "robot frame", [page])


def _ready(services: Any, blockers: list[Blocker]) -> Step:
    title = "Ready for Apply"
    if blockers:
        return Step("ready", title, WAITING, "Apply is refused: " + "; ".join(b.message for b in blockers))
    why = "nothing stops Apply: select the four teats on the operator page, then Apply cups"
    estop = services.estop_state() if hasattr(services, "estop_state") else {}
    if estop.get("latched"):  # not one of Apply's blockers (the latch is checked with the selection)
        why += " (the E-stop is latched: Reset first)"
    return Step("ready", title, DONE, why, [_link("Operator page", "index.html")])
