"""GET /api/v1/cows/{tag}; PUT /api/v1/cows/{tag}/pattern {"tips_mm": [[x,y,z]×4]} (robot frame;
stored in her own cluster frame, core/teat_pattern.py); POST /api/v1/cows/{tag}/arrive (she is
in the stall now: her pattern feeds the misidentification check of the next selections)."""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.auth import Operator, Viewer
from server.routers.deps import ServicesDep
from server.services import BadInput, Services

router = APIRouter(prefix="/cows", tags=["cows"])


def four_tips(value: Any) -> list[list[float]]:
    if not isinstance(value, (list, tuple)) or len(value) != 4:
        count = len(value) if isinstance(value, (list, tuple)) else "not a list"
        raise ValueError(f"expected four [x, y, z] tips in mm (teats 1–4), got {count}")
    tips = []
    for index, point in enumerate(value):
        if not isinstance(point, (list, tuple)) or len(point) != 3:
            raise ValueError(f"tip {index} (teat {index + 1}): expected [x, y, z]")
        if any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)) for x in point):
            raise ValueError(f"tip {index} (teat {index + 1}): coordinates must be finite numbers (mm)")
        tips.append([float(x) for x in point])
    return tips


class Tips(BaseModel):
    model_config = ConfigDict(extra="forbid")
    tips_mm: list[list[float]]
    _tips = field_validator("tips_mm", mode="before")(four_tips)


class PatternBody(Tips):
    method: str = "operator_verified"
    note: str | None = None


def _tag(tag: str) -> str:
    from server.storage.cows import _tag as check  # noqa: PLC0415 - the storage's own rule

    try:
        return check(tag)
    except ValueError as error:
        raise BadInput("tag", str(error).removeprefix("tag_id: ")) from None


def cow_json(services: Services, tag: str) -> dict:
    record = services.cows.get(tag)
    if record is None:
        raise HTTPException(404, f"tag: no cow with tag {tag!r}")
    latest = record.latest
    pattern = None
    if latest is not None:
        pattern = {"revision": latest.revision, "kind": latest.kind, "method": latest.method,
                   "measured_at": latest.measured_at, "points_mm": latest.pattern.points_mm.round(3).tolist(),
                   "frame": "cluster"}
    return {"tag": record.tag_id, "name": record.name, "created_at": record.created_at, "pattern": pattern,
            "revisions": len(services.cows.history(tag)), "in_stall": services.cow_tag == record.tag_id,
            "hock_width_mm": services.cow_hock_width_mm if services.cow_tag == record.tag_id else None}


@router.get("/{tag}")
def get_cow(tag: str, principal: Viewer, services: ServicesDep) -> dict:
    return cow_json(services, _tag(tag))


@router.put("/{tag}/pattern")
def put_pattern(tag: str, body: PatternBody, principal: Operator, services: ServicesDep) -> dict:
    tag = _tag(tag)
    try:
        revision = services.cows.set_measured_pattern(tag, body.tips_mm, method=body.method, note=body.note)
    except ValueError as error:
        raise BadInput("tips_mm", str(error).removeprefix("tips_mm: ")) from None
    services.recorder.record("pattern", {"tag": tag, "tips_robot_mm": body.tips_mm, "revision": revision.revision,
                                         "method": body.method}, actor=principal.name)
    services.bus.publish("cow", {"tag": tag, "event": "pattern", "revision": revision.revision})
    return cow_json(services, tag)


class Arrival(BaseModel):
    model_config = ConfigDict(extra="forbid")
    # What the herd records know of her (Table 2.1: 184 ± 40 mm, 115–256 mm): the planner's band
    # between her hind legs is hers instead of the worst case (on a rotary platform it sets how fast
    # the robot can follow the stall in and out).
    hock_width_mm: float | None = Field(default=None, gt=50.0, lt=400.0, allow_inf_nan=False)


@router.post("/{tag}/arrive")
def arrive(tag: str, principal: Operator, services: ServicesDep, body: Arrival | None = None) -> dict:
    tag = _tag(tag)
    services.cows.register(tag)
    with services._lock:
        changed = services.cow_tag != tag
        services.cow_tag = tag
        services.cow_hock_width_mm = None if body is None else body.hock_width_mm
    if changed and services.live is not None:
        services.live.stop_following(f"cow {tag} arrived: select her teats")
    services.recorder.record("cow", {"tag": tag, "event": "arrived",
                                     "hock_width_mm": services.cow_hock_width_mm}, actor=principal.name)
    services.bus.publish("cow", {"tag": tag, "event": "arrived"})
    return cow_json(services, tag)
