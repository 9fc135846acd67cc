"""Bring-up: make a freshly connected lab able to run a job.

Order (each step blocks until done, errors name the device):
1. the robot controller: clear a fault or released E-stop (RESET), refuse if the E-stop is pressed;
2. servos: clear faults, enable (CiA 402 → operation enabled), home each (angle 0 at its home
   sensor, thesis §2.1.4) — the arms fold to their home sensors, so this happens with the robot
   at neutral or wherever it stands clear of the cow;
3. linear axes: leave an alarm (soft reset, unlock), home all four (optical home switches);
4. robot to neutral (config/motion.toml [neutral]) at the fast speed, vacuum pads off.

`return_cups_to_stand(lab)` (simulation only) is the operator putting the cups back on the stand
after milking, so the next job finds them there.
"""

from __future__ import annotations

from typing import Any

from core.planning.limits import MotionLimits
from core.planning.mothership import PAD_OUTPUTS, neutral_pose
from drivers.servo import ServoState


def prepare_lab(lab: Any, limits: MotionLimits | None = None, *, home_timeout_s: float = 30.0,
                to_neutral: bool = True) -> dict[str, Any]:
    """Bring the lab up for a job; returns what was done. The lab must be connected."""
    limits = limits if limits is not None else MotionLimits.from_mapping(lab.motion_table)
    done: dict[str, Any] = {}
    inputs = lab.io.inputs()
    if inputs.get("estop"):
        raise RuntimeError("the E-stop input is active: release the E-stop before bring-up")
    refresh = getattr(lab.robot, "refresh_status", None)
    state = refresh() if refresh is not None else None
    if state in (None, "FAULT", "ESTOP"):
        lab.robot.reset()
    done["robot"] = refresh() if refresh is not None else "reset"

    for servo in lab.servos:
        # the planner's servo limits are the drives' profile (config/motion.toml [servo])
        if hasattr(servo, "speed_rad_s"):
            servo.speed_rad_s = limits.servo_speed_rad_s
            servo.accel_rad_s2 = limits.servo_acceleration_rad_s2
        if servo.state in (ServoState.FAULT, ServoState.FAULT_REACTION_ACTIVE):
            servo.fault_reset()
        servo.enable()
    for servo in lab.servos:
        servo.home(timeout_s=home_timeout_s)
    done["servos"] = [servo.angle_rad() for servo in lab.servos]

    status = lab.linear.status()
    if status.needs_reset or status.state in ("Hold", "Run"):
        status = lab.linear.soft_reset()
    lab.linear.home(timeout_s=home_timeout_s)
    done["linear"] = lab.linear.positions_mm().tolist()

    for name in PAD_OUTPUTS:
        lab.io.set_output(name, False)
    if to_neutral:
        lab.robot.move_linear(neutral_pose(limits), speed=limits.robot_fast_speed_mm_s, wait=True,
                              timeout_s=60.0)
    done["robot_pose_mm"] = lab.robot.pose()[:3, 3].round(3).tolist()
    return done


def return_cups_to_stand(lab: Any) -> None:
    """Simulation only: every cup back on the stand (the operator refills it after milking)."""
    world = getattr(lab, "world", None)
    if world is None or world.cups is None:
        raise RuntimeError("return_cups_to_stand: only in simulation (the lab has no world)")
    with world._lock:  # noqa: SLF001 - the world's cups share its lock
        world.cups.reset()
    world.update(lab.clock.now_s())


def wait_clock(lab: Any, duration_s: float) -> None:
    """Let `duration_s` of clock time pass (e.g. for a rig to settle)."""
    lab.clock.sleep_s(duration_s)


__all__ = ["prepare_lab", "return_cups_to_stand", "wait_clock"]
