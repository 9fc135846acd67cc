"""One operator in control of the robot at a time (issue 18, "Access").

The holder is a token (server.auth.Principal: its id, name and role). The first operator to make a
selection, apply, reset or detect-and-apply when no one holds control takes it implicitly; while it
is held, those actions by any other token are refused (409, `ControlRefused`, naming the holder) until
that token takes control explicitly with `POST /api/v1/control/take`. Every change of holder is in
the audit log. E-stop is never subject to control: every signed-in role may stop the robot.

An automation client that uses one token throughout holds control with it and never notices.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

__all__ = ["Control", "ControlRefused", "Holder", "require_control", "announce"]


@dataclass(frozen=True)
class Holder:
    token_id: int
    name: str
    role: str
    since: str       # ISO 8601 UTC, when this token took control
    taken_by: str    # "take" (explicit), or the action that took it implicitly: "selection", "apply", ...

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


class ControlRefused(Exception):
    """Another token holds control (409): the message names it and says how to take control."""

    def __init__(self, holder: Holder, action: str) -> None:
        self.holder, self.action = holder, action
        super().__init__(
            f"control: {holder.name} ({holder.role}) holds control of the robot since {holder.since}, so your "
            f"{action} is refused; take control explicitly with POST /api/v1/control/take (the Take control "
            f"button; recorded in the audit log), or ask {holder.name} to release it")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


class Control:
    """The control holder; thread-safe (routers run on the event loop and in the thread pool)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holder: Holder | None = None

    @property
    def holder(self) -> Holder | None:
        with self._lock:
            return self._holder

    def claim(self, principal: Any, action: str) -> Holder | None:
        """Before `action` by `principal`: the new holder if it took control now (no one held it),
        None if it already held it; ControlRefused if another token does."""
        with self._lock:
            holder = self._holder
            if holder is not None and holder.token_id == principal.token_id:
                return None
            if holder is not None:
                raise ControlRefused(holder, action)
            self._holder = Holder(principal.token_id, principal.name, principal.role, _now(), action)
            return self._holder

    def take(self, principal: Any) -> tuple[Holder | None, bool]:
        """(whom it was taken from — None if no one held it, whether it changed hands: False if
        `principal` held it already)."""
        with self._lock:
            previous = self._holder
            if previous is not None and previous.token_id == principal.token_id:
                return None, False
            self._holder = Holder(principal.token_id, principal.name, principal.role, _now(), "take")
            return previous, True

    def release(self, principal: Any) -> Holder | None:
        """The holder released (None: no one held control); ControlRefused if another token holds it."""
        with self._lock:
            holder = self._holder
            if holder is not None and holder.token_id != principal.token_id:
                raise ControlRefused(holder, "release")
            self._holder = None
            return holder

    def drop(self, token_id: int) -> Holder | None:
        """A revoked token loses control: the holder dropped, or None if it did not hold it."""
        with self._lock:
            holder = self._holder
            if holder is None or holder.token_id != int(token_id):
                return None
            self._holder = None
            return holder

    def as_json(self) -> dict[str, Any]:
        holder = self.holder
        return {"holder": None if holder is None else holder.as_json()}


def announce(services: Any) -> None:
    """The holder changed: the event socket says so and the next state snapshot carries it now."""
    services.bus.publish("control", services.control.as_json())
    services.monitor_nudge()


def require_control(services: Any, principal: Any, action: str) -> None:
    """Refuse `action` (ControlRefused → 409) unless `principal` holds control; take it if no one does."""
    taken = services.control.claim(principal, action)
    if taken is not None:
        services.audit.record(principal, "control_take", target=principal.name,
                              detail={"implicit": True, "action": action})
        announce(services)
