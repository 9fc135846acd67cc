"""Every message of the console's API, defined once (issue 18, "One definition of every message").

Request bodies are validated at the boundary and refuse what they do not know (`extra="forbid"`;
a 422 names the field). Answers are `Message`s: they declare, with types, every field the server
sends today, so the OpenAPI document (`/openapi.json`, `/docs`) is complete, and they let further
fields through (`extra="allow"`) so a new field never breaks an answer. A `Message` serialises what
it was given and nothing more: a declared field the server did not send stays absent (no `null`
is added), so declaring a model changes no answer. The routers name these models as their
`response_model`; the Python client (server/client.py) reads answers into them and sends the
request models, so the server and its client share one definition of each message.

Units and frames follow the rest of the code: mm, s, rad (degrees only in `_deg` names), robot
frame unless a name says otherwise, teats in the thesis's order 1–4.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal, get_args

import numpy as np
from pydantic import (BaseModel, ConfigDict, Discriminator, Field, SerializerFunctionWrapHandler, Tag, TypeAdapter,
                      field_validator, model_serializer)

Role = Literal["viewer", "operator", "admin"]
Vec2 = list[float]  # [u, v] pixels
Vec3 = list[float]  # [x, y, z] mm
Matrix4 = list[list[float]]  # a 4×4 homogeneous transform, row-major


class Message(BaseModel):
    """An answer (or an event's data): declared fields typed, further fields allowed, and only what
    was given serialised (see the module docstring)."""

    model_config = ConfigDict(extra="allow")
    # fields serialised even when left at their default (a message's `type` tag)
    always_sent: ClassVar[frozenset[str]] = frozenset()

    @model_serializer(mode="wrap")
    def _only_what_was_sent(self, handler: SerializerFunctionWrapHandler):  # noqa: ANN202 - no return type:
        # pydantic would document the answer as that type; without one the schema is the model's fields
        data = handler(self)
        declared, given, always = type(self).model_fields, self.model_fields_set, self.always_sent
        return {key: value for key, value in data.items() if key in given or key in always or key not in declared}


class Body(BaseModel):
    """A request body: unknown fields are refused (422 naming them), and so is a value of another JSON
    type than its field's (strict): `"enabled": 0`, `"frame_id": false` or `"seed": 1.0` is a 422 naming
    the field, not a silent False, 0 or 1 (issue 18's fuzzing found them accepted). An integer is a number."""

    model_config = ConfigDict(extra="forbid", strict=True)


def file_answer(media_type: str | None, description: str) -> dict[int, dict[str, Any]]:
    """The OpenAPI entry (a route's `responses=`) of a route that answers bytes, not a JSON message."""
    return {200: {"description": description, **({} if media_type is None else {"content": {media_type: {}}})}}


# -- errors -------------------------------------------------------------------------------------


# The largest INTEGER SQLite stores: an id or offset beyond it is refused at the boundary (422 naming
# it), not passed to the database (an OverflowError, a 500; issue 18's fuzzing found GET /audit's offset).
SQLITE_INTEGER_MAX = 2**63 - 1


class ErrorBody(Message):
    """Every error: `message` starts with the field (`left[2]: …`); `detail` is FastAPI's list of
    {loc, msg, type} for bad input, or the same text."""

    detail: Any
    message: str


# -- health and sign-in -------------------------------------------------------------------------


class Health(Message):
    status: str
    version: str
    mode: str = Field(description='"sim" or "hardware"')
    viser_port: int | None = None


class SignIn(Body):
    token: str = Field(min_length=1, max_length=200)


class NewToken(Body):
    role: Role
    name: str | None = Field(default=None, max_length=64)


class Me(Message):
    name: str
    role: Role


class SignedOut(Message):
    signed_out: bool


class CreatedToken(Message):
    token: str = Field(description="shown once: only its hash is stored")
    name: str
    role: Role
    id: int


class TokenInfo(BaseModel):
    id: int
    name: str
    role: Role
    created_at: str
    revoked_at: str | None
    active: bool


class TokenList(BaseModel):
    tokens: list[TokenInfo]


class Revoked(BaseModel):
    token: TokenInfo
    revoked_now: bool = Field(description="false: it was revoked already")
    lost_control: bool = Field(description="it held control of the robot, now no one does")


# -- cameras ------------------------------------------------------------------------------------


class Freeze(Body):
    frozen: bool
    frame_id: int | None = Field(default=None, ge=0, description=(
        "freeze on this buffered pair (e.g. the one a detection ran on) rather than the newest"))


class CameraInfo(Message):
    name: str
    width_px: int
    height_px: int
    stream: str
    frame: str


class Cameras(Message):
    cameras: list[CameraInfo]
    frozen: bool
    frozen_frame_id: int | None
    latest_frame_id: int | None
    buffered_frame_ids: list[int]
    fps: float


class Frozen(Message):
    frozen: bool
    frame_id: int | None


# -- selection ----------------------------------------------------------------------------------


def four_pixels(value: Any) -> list[list[float] | None]:
    """Four [u, v] pixels (finite numbers), or null for a teat not visible in this image."""
    if not isinstance(value, (list, tuple)):
        raise ValueError("expected four [u, v] pixels (teats 1–4), null for a teat not visible in this image")
    if len(value) != 4:
        raise ValueError(f"expected four [u, v] pixels (teats 1–4), got {len(value)}")
    pixels: list[list[float] | None] = []
    for index, point in enumerate(value):
        if point is None:  # not visible in this image
            pixels.append(None)
            continue
        if not isinstance(point, (list, tuple)) or len(point) != 2:
            raise ValueError(f"point {index} (teat {index + 1}): expected [u, v], or null if it is not visible "
                             f"in this image; got {point!r:.40}")
        pair = []
        for x in point:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ValueError(f"point {index} (teat {index + 1}): pixel coordinates must be numbers")
            if not math.isfinite(float(x)):
                raise ValueError(f"point {index} (teat {index + 1}): pixel coordinates must be finite (no NaN/inf)")
            pair.append(float(x))
        pixels.append(pair)
    return pixels


class Selection(Body):
    """POST /selection: the eight clicks (null for a teat not visible in that image)."""

    frame_id: int = Field(ge=0)
    left: list[list[float] | None]
    right: list[list[float] | None]
    snap: bool = False
    sigma_px: Annotated[float | None, Field(gt=0, le=100, allow_inf_nan=False)] = None
    covariance_px2: list[list[float]] | None = None

    _pixels = field_validator("left", "right", mode="before")(four_pixels)

    @field_validator("covariance_px2", mode="before")
    @classmethod
    def positive_definite(cls, value: Any) -> Any:
        if value is None:
            return None
        try:
            matrix = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("expected a 2×2 matrix of numbers") from None
        if matrix.shape != (2, 2):
            raise ValueError(f"expected a 2×2 matrix, got shape {matrix.shape}")
        if not np.all(np.isfinite(matrix)):
            raise ValueError("must be finite (no NaN/inf)")
        if not np.allclose(matrix, matrix.T, atol=1e-9 * max(1.0, float(np.abs(matrix).max()))):
            raise ValueError("must be symmetric")
        if np.linalg.eigvalsh(matrix).min() <= 0:
            raise ValueError("must be positive definite (both eigenvalues > 0)")
        return matrix.tolist()


TeatSource = Literal["stereo", "pattern", "repaired"]


class TeatAnswer(Message):
    """One teat's final estimate (server/estimation.py `selection_to_json`)."""

    id: int = Field(ge=1, le=4)
    camera_mm: Vec3 = Field(description="the final estimate in the left camera's frame")
    robot_mm: Vec3 = Field(description="the final estimate: what the placement uses (= tips_robot_mm[id - 1])")
    measured_robot_mm: Vec3 | None = Field(default=None, description=(
        "where the triangulation put it; null when not triangulated (source: pattern)"))
    sigma_mm: Vec3 = Field(description="1σ of the final estimate per robot axis")
    residual_px: list[float | None] = Field(description="left, right; null where not clicked")
    source: TeatSource = Field(description=(
        '"stereo" triangulated; "pattern" placed from her stored pattern (not visible in one image); '
        '"repaired" measured, found misidentified and replaced by her pattern\'s prediction'))


class Misidentification(Message):
    status: Literal["unchecked", "ok", "repaired", "rejected"]
    reason: str
    repaired_teat: int | None = None
    repaired_error_mm: float | None = None
    relabelled: bool | None = None
    permutation: list[int] | None = None


class ArmPlacement(Message):
    arm: int
    reachable: bool
    linear_mm: float
    theta_deg: float
    cup_target_mm: Vec3
    cup_position_mm: Vec3
    reasons: list[str]


class Placement(Message):
    reachable: bool
    reasons: list[str]
    centroid_mm: Vec3
    phi_deg: float
    flange_xyz_mm: Vec3
    arms: list[ArmPlacement]


class SnapReport(Message):
    found: bool
    moved_px: float
    reason: str | None = None


class SidePixels(Message):
    raw: list[Vec2 | None]
    used: list[Vec2 | None]
    snap: list[SnapReport]


class HandedToJob(Message):
    """A selection given to the job waiting for it (POST /apply with wait_for_selection)."""

    job_id: str
    accepted: bool
    reasons: list[str] | None = None
    platform: dict[str, Any] | None = None


class SelectionAnswer(Message):
    """POST /selection's answer (also the "selection" event's data and GET /teats)."""

    selection_id: int
    frame_id: int | None
    timestamp_s: float
    method: str
    sigma_px: float
    cow: str | None
    snap: bool
    teats: list[TeatAnswer]
    tips_robot_mm: list[Vec3] = Field(description="what the placement used, teats 1–4")
    misidentification: Misidentification
    placement: Placement
    usable: bool = Field(description="cups may be applied: reachable, and the pattern check did not refuse")
    reprojected_px: dict[str, list[Vec2 | None]]
    pixels: dict[str, SidePixels]
    tracked: dict[str, Any] | None = Field(default=None, description="the console's teat tracker after it")
    job: HandedToJob | None = None


class LatestSelection(SelectionAnswer):
    """GET /teats: the latest selection, or `{selection_id: null, teats: []}` before one."""

    selection_id: int | None = None
    frame_id: int | None = None
    timestamp_s: float | None = None
    method: str | None = None
    sigma_px: float | None = None
    cow: str | None = None
    snap: bool | None = None
    teats: list[TeatAnswer] = Field(default_factory=list)
    tips_robot_mm: list[Vec3] | None = None
    misidentification: Misidentification | None = None
    placement: Placement | None = None
    usable: bool | None = None
    reprojected_px: dict[str, list[Vec2 | None]] | None = None
    pixels: dict[str, SidePixels] | None = None


class Epipolar(Message):
    cam: str
    other: str
    pixel: Vec2
    points: list[Vec2] = Field(description="the curve in the other image (distorted pixels)")


# -- detection and automatic apply --------------------------------------------------------------


class DetectRequest(Body):
    frame_id: int | None = Field(default=None, ge=0)
    scene: Literal["lab", "parlour", "auto"] | None = Field(default=None, description=(
        "what to look for; the console's detect_scene setting when absent"))


class DetectedTeat(Message):
    id: int
    left: Vec2 | None
    right: Vec2 | None
    robot_mm: Vec3 | None = None
    sigma_mm: Vec3 | None = None
    score: float
    source: str = Field(description='"stereo", "pattern" or "missing"')


class Detection(Message):
    frame_id: int
    scene: str
    teats: list[DetectedTeat]
    candidates: dict[str, int]
    cow: str | None
    notes: list[str]
    elapsed_ms: float


class AutoApply(Body):
    enabled: bool
    min_score: Annotated[float | None, Field(gt=0, le=1, allow_inf_nan=False, description=(
        "apply only when every teat's detection score is at least this (absent: keep the current one)"))] = None


class AutoApplySetting(Message):
    enabled: bool
    min_score: float
    changed_by: str | None = None
    changed_at: str | None = None


class DetectionSummary(Message):
    frame_id: int
    min_score: float
    scores: list[float]
    teats: list[DetectedTeat]


# -- jobs ---------------------------------------------------------------------------------------


class Apply(Body):
    selection_id: int | None = Field(default=None, description="must be the latest selection if given")
    wait_for_selection: bool = Field(default=False, description=(
        "start the cups' retrieval now and take the teats from the next usable selection (the overlapped "
        "schedule, thesis Fig. 2.10; on a rotary platform the cups must be ready before the stall passes)"))


class PlatformPrediction(Message):
    kind: str
    omega_rad_s: float | None = None
    stall_speed_mm_s: float | None = None
    centre_robot_mm: list[float] | None = None
    hock_width_mm: float | None = None


class Applied(Message):
    """202 from POST /apply: the job runs."""

    job_id: str
    selection_id: int | None
    teats_tracked: bool
    platform: PlatformPrediction | None
    waiting_for_selection: bool | None = None


class AutoApplied(Applied):
    automatic: bool
    detection: DetectionSummary


class JobStateChange(Message):
    state: str
    t_s: float | None


class JobCup(Message):
    cup: int
    state: str
    teat: int | None = None
    engaged: bool | None = None
    opening_mm: Vec3 | None = None
    verified: bool | None = None


class Job(Message):
    """A job as the executor records it (server/executor/job.py); times in clock seconds."""

    job_id: str
    schedule: str
    cow_tag: str | None = None
    state: str = Field(description="idle, waiting_for_teats, retrieving, approaching, positioning, applying, "
                                   "releasing, retracting, then done | aborted | fault; interrupted: the "
                                   "console stopped while it ran (read back from the journal at the next start)")
    created_s: float | None = None
    ended_s: float | None = None
    teats_known_s: float | None = None
    cups_released_s: float | None = None
    cups_on_time_s: float | None = None
    teats_robot_mm: list[Vec3] | None = None
    reason: str | None = None
    reasons: list[str] = Field(default_factory=list)
    states: list[JobStateChange] = Field(default_factory=list)
    steps: list[dict[str, Any]] = Field(default_factory=list)
    cups: list[JobCup] = Field(default_factory=list)
    placement_error_mm: list[dict[str, Any]] | None = None
    retracted: bool | None = None
    stop: dict[str, Any] | None = None
    planned: dict[str, Any] = Field(default_factory=dict)
    outcome: dict[str, Any] | None = None


FINAL_JOB_STATES = ("done", "aborted", "fault", "interrupted")


class Jobs(Message):
    """A page of jobs, oldest first (GET /jobs?limit=&before=)."""

    jobs: list[Job]
    total: int = Field(description="every job this console knows, in all pages")
    next_before: str | None = Field(default=None, description="the `before` of the page of older jobs; null when "
                                                              "this page starts at the first job")


class RecoveryConfirm(Body):
    confirm: bool = Field(description="true: retract from where the devices are now (down, arms folded, out "
                                      "through the cow's entry point if under her) and account for every cup")


class RecoveryCup(Message):
    cup: int
    state: str = Field(description="on_stand | held | attached | dropped, or unknown (no sensor says)")
    teat: int | None = None
    last_known_state: str | None = Field(default=None, description="as the interrupted job last recorded it")
    accounted: bool


class RecoveryResult(Message):
    ok: bool | None = None
    reason: str | None = None
    by: str | None = None
    started_at: str | None = None
    ended_at: str | None = None
    under_cow: bool | None = None
    start_mm: Vec3 | None = None
    end_mm: Vec3 | None = None
    entry_mm: Vec3 | None = None
    cups: list[RecoveryCup] | None = None
    cups_accounted: bool | None = None


class Recovery(Message):
    """GET/POST /recovery and /state's `recovery` (server/crash_recovery.py): after a restart that found
    a job the console never saw end, nothing moves until an operator confirms the recovery."""

    needed: bool
    state: str = Field(description="not needed | needed | running | done | failed")
    job_ids: list[str] = Field(description="the interrupted jobs it is for")
    interrupted_at_start: list[str]
    result: RecoveryResult | None = None
    how: str | None = None


# -- E-stop -------------------------------------------------------------------------------------


class EstopAnswer(Message):
    latched: bool
    source: str
    at: str
    latched_by: str | None = None
    stopped: list[str]
    errors: list[str]


class ResetAnswer(Message):
    by: str
    at: str
    errors: list[str]


# -- state and events ---------------------------------------------------------------------------


class RobotState(Message):
    T_robot_flange: Matrix4 | None = None
    xyz_mm: Vec3 | None = None
    moving: bool | None = None
    error: str | None = None


class EffectorState(Message):
    linear_mm: list[float] | None = None
    servo_rad: list[float] | None = None
    x_L_mm: list[float] | None = None
    theta_rad: list[float] | None = None
    linear_error: str | None = None
    servo_error: str | None = None
    joints_error: str | None = None


class CupState(Message):
    cup: int | None = None
    state: str | None = None
    opening_mm: Vec3 | None = None
    teat: int | None = None
    engaged: bool | None = None
    error: str | None = None


class EstopState(Message):
    latched: bool
    source: str | None
    latched_by: str | None
    at: str | None
    last_stop: dict[str, Any] | None = None


class StateJob(Job):
    running: bool
    schedule: str | None = None


class Holder(BaseModel):
    token_id: int
    name: str
    role: Role
    since: str = Field(description="ISO 8601 UTC")
    taken_by: str = Field(description='"take" (explicitly), or the action that took it: "selection", "apply", ...')


class ControlHolder(Message):
    holder: Holder | None


class Fault(Message):
    at: str
    source: str
    message: str


class Blocker(Message):
    code: str = Field(description="no_calibration, no_transform, stale_transform, device_disconnected, "
                                  "not_homed, bringing_up, recovery_needed")
    message: str


class CameraState(Message):
    frozen: bool
    frozen_frame_id: int | None
    latest_frame_id: int | None
    fps: float
    idle: bool


class DeviceStatus(Message):
    state: str = Field(description="connected | disconnected | faulted")
    kind: str
    port: str | None
    error: str | None
    fix: str | None
    since: str | None
    attempts: int
    retry_in_s: float | None


class State(Message):
    """GET /state and the "state" event: the state monitor's latest snapshot (server/services.py)."""

    mode: str
    t_s: float
    at: str
    robot: RobotState | None = None
    effector: EffectorState | None = None
    vacuum: dict[str, Any] | None = Field(default=None, description="each output on or off (or {error})")
    inputs: dict[str, Any] | None = None
    devices_age_s: float
    devices_sample_s: float | None = None
    cups: list[CupState]
    executor: dict[str, Any] | None = None
    job: StateJob | None
    monitor: dict[str, Any] | None = None
    faults: list[Fault]
    estop: EstopState
    cow: str | None
    control: ControlHolder | None = None
    tracker: dict[str, Any] | None = None
    tracking: dict[str, Any] | None = Field(default=None, description="the live tracker (server/live_tracking.py)")
    platform: dict[str, Any] | None = None
    bringup: dict[str, Any]
    devices: dict[str, DeviceStatus] | None = None
    calibration: dict[str, Any] | None = None
    apply_blockers: list[Blocker] = Field(default_factory=list)
    cameras: CameraState
    recovery: Recovery | None = None


class Event(Message):
    """One message of WS /ws (and of GET /events): its `type`, its `data`, the wall time `t`, the bus's `seq`."""

    type: str
    data: Any = None
    t: float | None = None
    seq: int | None = None


class Events(Message):
    events: list[Event]


# -- cows ---------------------------------------------------------------------------------------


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


class Tips(Body):
    tips_mm: list[list[float]]
    _tips = field_validator("tips_mm", mode="before")(four_tips)


class PatternBody(Tips):
    method: str = "operator_verified"
    note: str | None = None


class Arrival(Body):
    # What the herd records know of her (Table 2.1: 184 ± 40 mm, 115–256 mm): the planner's band
    # between her hind legs is hers instead of the worst case (on a rotary platform it sets how fast
    # the robot can follow the stall in and out).
    hock_width_mm: float | None = Field(default=None, gt=50.0, lt=400.0, allow_inf_nan=False)


class StoredPattern(Message):
    revision: int
    kind: str
    method: str | None
    measured_at: str | None
    points_mm: list[Vec3] = Field(description="in her own cluster frame")
    frame: str


class Cow(Message):
    tag: str
    name: str | None
    created_at: str | None
    pattern: StoredPattern | None
    revisions: int
    in_stall: bool
    hock_width_mm: float | None = None


# -- simulation ---------------------------------------------------------------------------------


SIM_MOVEMENT_MAX_MM = 100.0  # a step or a kick of the udder, not a cow leaving the stall


class NewCow(Body):
    seed: int = Field(ge=0, le=2**31 - 1)
    # how the cameras draw her: "lab" (teats with a tip hole) or "parlour" (drivers/sim/parlour_cow.py);
    # default: the world's configured scene ([world] scene in config/world.toml)
    scene: Literal["lab", "parlour"] | None = None
    # on a turning carousel: how far (mm of arc) upstream of its origin her stall is now, coming in
    # (default drivers/sim/world.py ARRIVE_UPSTREAM_MM); refused on a standing stall
    upstream_mm: float | None = Field(default=None, ge=0.0, le=20000.0, allow_inf_nan=False)


class CowMovementBody(Body):
    """A sudden movement of the cow in the stall, starting now (thesis §2.2.1: the cow-movement sensor)."""

    kind: Literal["step", "kick"] = "step"   # a step shifts the udder and stays; a kick goes out and back
    displacement_mm: list[float] = Field(min_length=3, max_length=3)
    duration_s: float = Field(default=0.3, gt=0.0, le=5.0)

    @field_validator("displacement_mm")
    @classmethod
    def _small(cls, value: list[float]) -> list[float]:
        for axis, v in zip("xyz", value):
            if not math.isfinite(v) or abs(v) > SIM_MOVEMENT_MAX_MM:
                raise ValueError(f"displacement_mm {axis} = {v}: must be finite and within ±{SIM_MOVEMENT_MAX_MM:g} mm")
        return value


class SimCamera(Message):
    fc: list[float]
    cc: list[float]
    kc: list[float]
    alpha_c: float
    width_px: int
    height_px: int
    T_robot_camera: Matrix4


class SimCup(Message):
    cup: int
    state: str
    opening_mm: Vec3
    teat: int | None
    engaged: bool


class SimTruth(Message):
    t_s: float
    tips_mm: list[Vec3]
    cups: list[SimCup]
    cow: Any = Field(description="her seed, null for the teat rig")
    scene: str
    cameras: dict[str, SimCamera]


class SimTips(Message):
    tips_mm: list[Vec3]


class SimCow(Message):
    seed: int | None
    scene: str
    hock_width_mm: float | None
    carousel: dict[str, Any] | None


class SimNewCow(SimCow):
    tips_mm: list[Vec3]


class SimMovement(Message):
    kind: str
    t_s: float
    displacement_mm: Vec3
    duration_s: float


class SimProjections(Message):
    frame_id: int
    timestamp_s: float
    left: list[Vec2 | None]
    right: list[Vec2 | None]
    tips_mm: list[Vec3] = Field(description="the true teat tips (robot frame, mm) at the frame's instant: a "
                                "swaying cow's teats are elsewhere a moment later (scoring only)")


class SimCups(Message):
    cups: list[SimCup]


# -- sessions -----------------------------------------------------------------------------------


class SessionInfo(Message):
    id: int
    started_at: str
    ended_at: str | None
    mode: str
    records: int


class Sessions(Message):
    current: int | None
    sessions: list[SessionInfo]


# -- calibration (issue 7) ----------------------------------------------------------------------


class CaptureBody(Body):
    frame_id: int | None = Field(default=None, ge=0, description="a buffered frame pair; default the latest")


class AutoCapture(Body):
    n_pairs: int = Field(default=20, ge=1, le=40)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class RunBody(Body):
    capture_ids: list[int] | None = Field(default=None, description="default: every capture")
    drop_outliers: bool = False


class SaveBody(Body):
    run_id: int = Field(ge=1)
    name: str = Field(min_length=1, max_length=64)
    overwrite: bool = Field(default=False, description="replace an existing calibration of that name")


class MarkerClick(Body):
    """The operator's click on the marker's dot in BOTH images (pixels, u right, v down)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    left: tuple[float, float] = Field(description="(u, v) in the left image")
    right: tuple[float, float] = Field(description="(u, v) in the right image")

    @field_validator("left", "right", mode="before")
    @classmethod
    def _array_as_pair(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value  # JSON has arrays; a strict Body wants the tuple


class RefitBody(Body):
    points: int = Field(default=48, ge=6, le=72, description="robot positions spread through the working volume")
    visits: int = Field(default=2, ge=1, le=4, description="passes through the cloud (averages the robot's "
                        "per-move error)")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    click: MarkerClick | None = Field(default=None, description="the marker's first position, clicked in both "
                                      "images at the robot's current pose: needed when no camera→robot transform "
                                      "is current (hardware bring-up); checked to lie inside the images")


class SavedCalibration(Message):
    name: str
    source: str = Field(description='"shipped" or "user"')
    active: bool | None = None


class CalibrationTask(Message):
    """A background run: a stereo calibration, an auto-capture or a camera→robot re-fit."""

    run_id: int
    kind: str
    status: str = Field(description="running | done | failed")
    progress: float
    message: str
    error: str | None
    result: dict[str, Any] | None
    started_at: float
    finished_at: float | None


class CalibrationStatus(Message):
    active: str | None
    stale: bool
    stale_message: str | None
    calibration_error: str | None
    restore_error: str | None
    folder: str
    board: str
    square_mm: float
    image_size_px: list[int] | None
    captures: int
    sim: bool
    T_robot_camera: Matrix4 | None


class CalibrationOverview(CalibrationStatus):
    saved: list[SavedCalibration]
    runs: list[CalibrationTask]


class BoardDetection(Message):
    cam: str
    frame_id: int
    found: bool
    reason: str | None
    pattern: str
    image_size_px: list[int]
    corners: list[Vec2] | None


class CalibrationCapture(Message):
    capture_id: int
    source: str
    frame_id: int | None
    corners: int
    thumb: str


class CalibrationCaptures(Message):
    captures: list[CalibrationCapture]


class Deleted(Message):
    deleted: int


class SavedList(Message):
    saved: list[SavedCalibration]
    active: str | None


class Saved(Message):
    name: str
    source: str
    path: str | None = None
    T_robot_camera: bool | None = None


class CalibrationComparison(Message):
    a: str
    b: str
    camera_frame: dict[str, Any]
    robot_frame_mm: dict[str, float] | None = None


# -- experiments (issue 8) ----------------------------------------------------------------------


class StartRun(Body):
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    quick: bool = Field(default=True, description="fewer repetitions (a smoke run)")


class ExperimentInfo(Message):
    name: str
    description: str
    needs_truth: bool
    long_variant: Any = None
    params: list[str]


class ExperimentRun(Message):
    run_id: int
    experiment: str
    seed: int
    quick: bool
    status: str
    progress: float
    message: str | None
    error: str | None
    summary: dict[str, Any] | None
    files: list[str]
    started_at: float
    finished_at: float | None


class Experiments(Message):
    experiments: list[ExperimentInfo]
    runs: list[ExperimentRun]


# -- devices and set-up (issue 19) --------------------------------------------------------------


class Devices(Message):
    devices: dict[str, DeviceStatus]


class Reconnected(DeviceStatus):
    name: str


class BringUp(Message):
    bringup: dict[str, Any] = Field(description="{state: running | done | failed | not needed, ...}")


class SetupStep(Message):
    id: str
    title: str
    state: str
    why: str
    actions: list[dict[str, Any]]


class Setup(Message):
    ready: bool
    steps: list[SetupStep]
    apply_blockers: list[Blocker]


# -- control and audit (issue 18) ---------------------------------------------------------------


class You(BaseModel):
    token_id: int
    name: str
    role: Role


class ControlState(BaseModel):
    holder: Holder | None
    you: You
    yours: bool = Field(description="you hold control")
    previous: Holder | None = Field(default=None, description="take/release: whom it was taken from or "
                                                              "who released it")


class AuditEntry(BaseModel):
    id: int
    at: str = Field(description="ISO 8601 UTC")
    session_id: int | None
    token_id: int | None
    actor: str | None
    role: str | None
    action: str
    target: str | None
    detail: dict[str, Any]


class AuditPage(BaseModel):
    total: int
    limit: int
    offset: int
    entries: list[AuditEntry]


# -- the executor's events (server/executor/events.py) ------------------------------------------
#
# Told to the console by the executor's thread (`on_event`), recorded, and sent on WS /ws as the data
# of a "job" message ("fault" and "estop" for those two kinds). One model per `type`; a type not
# known here (a newer executor) is an `OtherExecutorEvent`, so nothing it says is lost.


class ExecutorEventBase(Message):
    type: str
    seq: int = Field(description="1, 2, … in the order the executor emitted them")
    job_id: str | None
    state: str = Field(description="the job's state then (or the executor's: idle, estopped, fault)")
    t_s: float = Field(description="clock time")
    wall_time: float = Field(description="epoch seconds, for a person")


class JobStarted(ExecutorEventBase):
    type: Literal["job_started"]
    schedule: str
    teats_known: bool


class JobStateEvent(ExecutorEventBase):
    type: Literal["state"]


class StepStarted(ExecutorEventBase):
    type: Literal["step_started"]
    step: str
    phase: str
    planned_start_s: float
    started_s: float


class StepDone(ExecutorEventBase):
    type: Literal["step_done"]
    step: str
    phase: str
    started_s: float | None
    ended_s: float | None


class CupsEvent(ExecutorEventBase):
    type: Literal["cups"]
    cups: list[JobCup]
    cup_counts: dict[str, int]


class TeatsEvent(ExecutorEventBase):
    type: Literal["teats"]
    tips_robot_mm: list[Vec3] | None
    application_s: float | None


class PlacementErrorEvent(ExecutorEventBase):
    type: Literal["placement_error"]
    cups: list[dict[str, Any]] | None


class ReattachEvent(ExecutorEventBase):
    type: Literal["reattach"]
    attempt: int
    missed_cups: list[int]
    aim_offsets_mm: list[list[float]]


class AbortEvent(ExecutorEventBase):
    type: Literal["abort"]
    reason: str


class ExecutorFault(ExecutorEventBase):
    type: Literal["fault"]
    reason: str


class ExecutorEstop(ExecutorEventBase):
    type: Literal["estop"]
    source: str
    latency_ms: float | None
    devices: dict[str, float] = Field(description="ms from the request to each device's stop written")
    errors: dict[str, str]


class ExecutorReset(ExecutorEventBase):
    type: Literal["reset"]
    cleared: Any = Field(description="what the latch held (who latched it), null if nothing")


class JobFinished(ExecutorEventBase):
    type: Literal["job_finished"]
    result: str = Field(description="done | aborted | fault")
    reason: str | None
    outcome: dict[str, Any] | None
    cups: list[JobCup]
    cup_counts: dict[str, int]
    cups_on_time_s: float | None
    placement_error_mm: list[dict[str, Any]] | None


class OtherExecutorEvent(ExecutorEventBase):
    """A type this console does not know yet (its fields pass through)."""


_EXECUTOR_EVENTS: dict[str, type[ExecutorEventBase]] = {
    get_args(model.model_fields["type"].annotation)[0]: model  # each model's Literal tag
    for model in (JobStarted, JobStateEvent, StepStarted, StepDone, CupsEvent, TeatsEvent, PlacementErrorEvent,
                  ReattachEvent, AbortEvent, ExecutorFault, ExecutorEstop, ExecutorReset, JobFinished)
}


def _executor_tag(value: Any) -> str:
    kind = value.get("type") if isinstance(value, dict) else getattr(value, "type", None)
    return kind if kind in _EXECUTOR_EVENTS else "other"


ExecutorEvent = Annotated[
    Annotated[JobStarted, Tag("job_started")] | Annotated[JobStateEvent, Tag("state")]
    | Annotated[StepStarted, Tag("step_started")] | Annotated[StepDone, Tag("step_done")]
    | Annotated[CupsEvent, Tag("cups")] | Annotated[TeatsEvent, Tag("teats")]
    | Annotated[PlacementErrorEvent, Tag("placement_error")] | Annotated[ReattachEvent, Tag("reattach")]
    | Annotated[AbortEvent, Tag("abort")] | Annotated[ExecutorFault, Tag("fault")]
    | Annotated[ExecutorEstop, Tag("estop")] | Annotated[ExecutorReset, Tag("reset")]
    | Annotated[JobFinished, Tag("job_finished")] | Annotated[OtherExecutorEvent, Tag("other")],
    Discriminator(_executor_tag),
]
EXECUTOR_EVENT = TypeAdapter(ExecutorEvent)


# -- WS /ws: every message, one tagged union on `type` -------------------------------------------


class CowEvent(Message):
    tag: str
    event: str = Field(description='"arrived" or "pattern"')
    revision: int | None = None


class DeviceEvent(DeviceStatus):
    name: str
    was: str = Field(description="its state before")


class CalibrationEvent(Message):
    event: str = Field(description="captured, progress, finished, stale, fresh")


class ExperimentEvent(Message):
    event: str = Field(description="progress or finished")
    run_id: int


class HelloData(Message):
    name: str
    role: Role
    state: State | None
    recent: list[Event] = Field(description="the last events (not state), oldest first")


class WsMessage(Message):
    """The envelope: `type` says what `data` is; `t` is the wall time it was sent (epoch s); `seq` the
    event bus's number (server/events.py)."""

    always_sent: ClassVar[frozenset[str]] = frozenset({"type"})
    type: str
    t: float | None = None
    seq: int | None = Field(default=None, description="1, 2, … one per message the bus publishes, the same on every "
                            "socket; a gap is superseded snapshots (state, progress) dropped for a slow client, "
                            "never anything else. hello: the last seq its `recent` covers; pong: none")


class HelloMessage(WsMessage):
    type: Literal["hello"] = "hello"
    data: HelloData


class StateMessage(WsMessage):
    type: Literal["state"] = "state"
    data: State


class JobMessage(WsMessage):
    type: Literal["job"] = "job"
    data: ExecutorEvent


class SelectionMessage(WsMessage):
    type: Literal["selection"] = "selection"
    data: SelectionAnswer


class FaultMessage(WsMessage):
    type: Literal["fault"] = "fault"
    data: Fault | ExecutorFault = Field(description="the console's fault, or the executor's fault event")


class EstopMessage(WsMessage):
    type: Literal["estop"] = "estop"
    data: EstopAnswer | ExecutorEstop = Field(description="the console's E-stop, or the executor's stop report")


class ResetMessage(WsMessage):
    type: Literal["reset"] = "reset"
    data: ResetAnswer


class CowMessage(WsMessage):
    type: Literal["cow"] = "cow"
    data: CowEvent


class FrozenMessage(WsMessage):
    type: Literal["frozen"] = "frozen"
    data: Frozen


class ControlMessage(WsMessage):
    type: Literal["control"] = "control"
    data: ControlHolder


class AutoApplyMessage(WsMessage):
    type: Literal["auto_apply"] = "auto_apply"
    data: AutoApplySetting


class DeviceMessage(WsMessage):
    type: Literal["device"] = "device"
    data: DeviceEvent


class CalibrationMessage(WsMessage):
    type: Literal["calibration"] = "calibration"
    data: CalibrationEvent


class ExperimentMessage(WsMessage):
    type: Literal["experiment"] = "experiment"
    data: ExperimentEvent


class PongMessage(WsMessage):
    """The answer to the client's `{"type": "ping", "data": …}`: its data back."""

    type: Literal["pong"] = "pong"
    data: Any = None


WS_MESSAGES: dict[str, type[WsMessage]] = {
    model.model_fields["type"].default: model
    for model in (HelloMessage, StateMessage, JobMessage, SelectionMessage, FaultMessage, EstopMessage,
                  ResetMessage, CowMessage, FrozenMessage, ControlMessage, AutoApplyMessage, DeviceMessage,
                  CalibrationMessage, ExperimentMessage, PongMessage)
}
AnyWsMessage = Annotated[
    HelloMessage | StateMessage | JobMessage | SelectionMessage | FaultMessage | EstopMessage | ResetMessage
    | CowMessage | FrozenMessage | ControlMessage | AutoApplyMessage | DeviceMessage | CalibrationMessage
    | ExperimentMessage | PongMessage,
    Field(discriminator="type"),
]
WS_MESSAGE = TypeAdapter(AnyWsMessage)


def ws_message(type_: str, data: Any, t: float | None) -> dict[str, Any]:
    """The envelope of a WS /ws message of `type_` (one of WS_MESSAGES; ValueError naming it
    otherwise). `data` must be plain JSON already; it is not validated here (the state goes out at
    ≥ 10 Hz and a selection's answer on the selection's latency path): tests validate every
    message against `WS_MESSAGE` (tests/server/test_ws_messages.py)."""
    if type_ not in WS_MESSAGES:
        raise ValueError(f"type: {type_!r} is not a WS /ws message; the types are {', '.join(WS_MESSAGES)} "
                         "(server/schemas.py)")
    message: dict[str, Any] = {"type": type_, "data": data}
    if t is not None:
        message["t"] = t
    return message
