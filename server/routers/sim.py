"""Simulation only (404 in hardware mode): the ground truth, moving the teats, a new cow (drawn in the
lab scene or the parlour scene), the true pixel projections of the tips in a buffered frame pair
(thesis numbering, teats 1–4)."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query

from server.auth import Operator, Viewer
from server.events import jsonable
from server.routers.deps import ServicesDep, get_services
from server.schemas import (SIM_MOVEMENT_MAX_MM, CowMovementBody, NewCow, SimCow, SimCups, SimMovement, SimNewCow,
                            SimProjections, SimTips, SimTruth, Tips)
from server.services import BadInput, Services


def require_sim(services: Annotated[Services, Depends(get_services)]) -> None:
    if not services.is_sim:
        raise HTTPException(404, "simulation only: this console drives real hardware")


router = APIRouter(prefix="/sim", tags=["sim"], dependencies=[Depends(require_sim)])


__all__ = ["router", "NewCow", "CowMovementBody", "SIM_MOVEMENT_MAX_MM"]  # bodies: server/schemas.py


def _cow_json(world: Any) -> dict:
    """The cow in the stall (None: the teat rig) and the scene the cameras draw."""
    cow = getattr(world, "cow", None)
    hock = getattr(cow, "hock_width_mm", None)
    return {"seed": None if cow is None else getattr(cow, "seed", None), "scene": getattr(world, "scene_kind", "lab"),
            "hock_width_mm": None if hock is None else round(float(hock), 1),
            "carousel": _carousel_json(world, cow)}


def _carousel_json(world: Any, cow: Any) -> dict | None:
    """A turning carousel's truth: its stall speed and how far upstream of its origin the stall is now."""
    carousel = getattr(cow, "carousel", None)
    if carousel is None or carousel.stall_speed_mm_s <= 0.0:
        return None
    now = world.clock.now_s()
    return {"stall_speed_mm_s": round(carousel.stall_speed_mm_s, 3), "radius_mm": carousel.radius_mm,
            "omega_rad_s": carousel.omega_rad_s, "upstream_mm": round(-carousel.angle_rad(now) * carousel.radius_mm, 2)}


def _camera_json(model: Any, T_robot_camera: Any) -> dict:
    return {"fc": jsonable(model.fc), "cc": jsonable(model.cc), "kc": jsonable(model.kc),
            "alpha_c": float(model.alpha_c), "width_px": int(model.width_px), "height_px": int(model.height_px),
            "T_robot_camera": np.round(np.asarray(T_robot_camera, dtype=float), 6).tolist()}


@router.get("/truth", response_model=SimTruth)
def truth(principal: Viewer, services: ServicesDep) -> dict:
    world = services.lab.world
    state = world.state()
    cups = [{"cup": r.index + 1, "state": str(getattr(r.state, "value", r.state)),
             "opening_mm": [round(float(x), 3) for x in r.opening_mm],
             "teat": None if r.teat is None else int(r.teat) + 1, "engaged": bool(r.engaged)} for r in state.cups]
    return {"t_s": state.t_s, "tips_mm": np.round(state.teats.tips_mm, 4).tolist(), "cups": cups,
            "cow": None if getattr(world, "cow", None) is None else getattr(world.cow, "seed", True),
            "scene": getattr(world, "scene_kind", "lab"),
            "cameras": {"left": _camera_json(world.camera_model("left"), state.T_robot_camera_left),
                        "right": _camera_json(world.camera_model("right"), state.T_robot_camera_right)}}


SIM_TEAT_MARGIN_MM = 500.0  # teats may sit this far outside the flange's workspace box, no further


@router.put("/teats", response_model=SimTips)
def put_teats(body: Tips, principal: Operator, services: ServicesDep) -> dict:
    """Move the teat rig's tips (robot frame, mm). Tips far from the robot are refused: the renderer
    and the world are built for a cow in the stall, not for arbitrary points."""
    workspace = getattr(services.lab.robot, "workspace", None)
    if workspace is not None:
        for index, tip in enumerate(body.tips_mm):
            for axis, value in zip("xyz", tip):
                low, high = workspace.bounds(axis)
                if not low - SIM_TEAT_MARGIN_MM <= value <= high + SIM_TEAT_MARGIN_MM:
                    raise BadInput(f"tips_mm[{index}]", f"{axis} = {value:g} mm is outside the simulated stall "
                                   f"({low - SIM_TEAT_MARGIN_MM:g} to {high + SIM_TEAT_MARGIN_MM:g} mm)")
    try:
        services.lab.world.set_teats(np.asarray(body.tips_mm, dtype=np.float64))
    except ValueError as error:
        raise BadInput("tips_mm", str(error)) from None
    services.recorder.record("sim", {"event": "set_teats", "tips_mm": body.tips_mm}, actor=principal.name)
    return {"tips_mm": np.round(services.lab.world.true_tips_robot(), 4).tolist()}


@router.post("/cow", response_model=SimNewCow)
def new_cow(body: NewCow, principal: Operator, services: ServicesDep) -> dict:
    """Bring in cow `seed` of the herd, drawn in `scene` (default: the configured one)."""
    from drivers.sim.world import ARRIVE_UPSTREAM_MM  # noqa: PLC0415

    world = services.lab.world
    upstream = body.upstream_mm
    if upstream is None and world.herd.carousel.stall_speed_mm_s > 0.0:
        upstream = ARRIVE_UPSTREAM_MM
    try:
        world.new_cow(body.seed, scene=body.scene, upstream_mm=upstream)
    except ValueError as error:
        raise BadInput("upstream_mm", str(error).removeprefix("upstream_mm: ")) from None
    services.recorder.record("sim", {"event": "new_cow", "seed": body.seed, "scene": world.scene_kind},
                             actor=principal.name)
    return {**_cow_json(world), "tips_mm": np.round(world.true_tips_robot(), 4).tolist()}


@router.get("/cow", response_model=SimCow)
def current_cow(principal: Viewer, services: ServicesDep) -> dict:
    """The cow in the stall (seed None: the teat rig is in use) and the scene the cameras draw."""
    return _cow_json(services.lab.world)


@router.post("/cow/movement", response_model=SimMovement)
def cow_movement(body: CowMovementBody, principal: Operator, services: ServicesDep) -> dict:
    """The cow moves suddenly: her teats move and the cow-movement input is on while it lasts."""
    try:
        movement = services.lab.world.move_cow(body.kind, body.displacement_mm, body.duration_s)
    except ValueError as error:
        raise HTTPException(409, str(error)) from None
    services.recorder.record("sim", {"event": "cow_movement", **body.model_dump()}, actor=principal.name)
    return {"kind": movement.kind, "t_s": round(movement.t_s, 4), "displacement_mm": list(movement.displacement_mm),
            "duration_s": movement.duration_s}


@router.get("/projections", response_model=SimProjections)
def projections(principal: Viewer, services: ServicesDep,
                frame_id: Annotated[int | None, Query(ge=0)] = None) -> dict:
    pair = services.frame_pair(frame_id)
    world = services.lab.world
    pixels = world.true_pixels(pair.left)
    return {"frame_id": pair.frame_id, "timestamp_s": pair.left.timestamp_s,
            "left": np.round(pixels["left"], 4).tolist(), "right": np.round(pixels["right"], 4).tolist(),
            "tips_mm": np.round(world.true_tips_robot(pair.left.timestamp_s), 4).tolist()}


@router.post("/cups/reset", response_model=SimCups)
def cups_to_stand(principal: Operator, services: ServicesDep) -> dict:
    """Every cup back on the stand (the operator refills the stand after milking)."""
    from server.executor import return_cups_to_stand  # noqa: PLC0415

    return_cups_to_stand(services.lab)
    services.recorder.record("sim", {"event": "cups_to_stand"}, actor=principal.name)
    return {"cups": truth(principal, services)["cups"]}
