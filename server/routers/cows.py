"""GET /api/v1/cows/{tag}; PUT /api/v1/cows/{tag}/pattern {"tips_mm": [[x,y,z]×4]} (robot frame;
stored in her own cluster frame, core/teat_pattern.py); POST /api/v1/cows/{tag}/arrive (she is
in the stall now: her pattern feeds the misidentification check of the next selections)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from server.auth import Operator, Viewer
from server.routers.deps import ServicesDep
from server.schemas import Arrival, Cow, PatternBody, Tips, four_tips
from server.services import BadInput, Services

router = APIRouter(prefix="/cows", tags=["cows"])


__all__ = ["router", "Tips", "PatternBody", "Arrival", "four_tips"]  # bodies: server/schemas.py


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


@router.get("/{tag}", response_model=Cow)
def get_cow(tag: str, principal: Viewer, services: ServicesDep) -> dict:
    return cow_json(services, _tag(tag))


@router.put("/{tag}/pattern", response_model=Cow)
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


@router.post("/{tag}/arrive", response_model=Cow)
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
