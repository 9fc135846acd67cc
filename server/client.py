"""A small typed Python client of the console's REST API v1, for automation (docs/client.md).

    from server.client import MothershipClient

    with MothershipClient("http://127.0.0.1:8000", token="ms_…") as client:
        client.sign_in()                                   # who the token is (401 → ApiError)
        frozen = client.freeze()
        selection = client.select(frozen.frame_id, left, right)
        job = client.apply(selection.selection_id)
        print(client.wait_for_job(job.job_id, timeout_s=300).outcome)

It signs in with a bearer token (`Authorization: Bearer …`): no cookie, so no CSRF header is
needed (a browser's cookie-signed state-changing request must carry `X-Mothership-Request: 1`).
Requests are the server's own request models (server/schemas.py), checked before anything is
sent — a bad value raises pydantic's ValidationError naming the field — and answers are read
into the server's response models. A refusal raises `ApiError` with the status and the server's
message, which starts with the field it is about (`left[2]: …`, `frame_id: …`).

Waiting (`wait_for_job`, `wait_until`) polls on wall time with a deadline: the console runs on
real time; a test waits for a condition, never for a fixed sleep.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel

from server.schemas import (FINAL_JOB_STATES, Applied, Apply, Arrival, AutoApplied, Cameras, Cow, DetectRequest,
                            Detection, EstopAnswer, Event, Events, Freeze, Frozen, Health, Job, Jobs, LatestSelection,
                            Me, NewCow, PatternBody, ResetAnswer, Selection, SelectionAnswer, SimNewCow,
                            SimProjections, SimTruth, State)

__all__ = ["ApiError", "MothershipClient", "JobTimeout", "API_PREFIX"]

API_PREFIX = "/api/v1"
M = TypeVar("M", bound=BaseModel)
Pixels = Sequence[Sequence[float] | None]


class ApiError(Exception):
    """The console refused a request: `status_code`, its `message` (starts with the field it is
    about) and the whole JSON `body`."""

    def __init__(self, method: str, path: str, status_code: int, message: str, body: Any) -> None:
        self.method, self.path, self.status_code, self.message, self.body = method, path, status_code, message, body
        super().__init__(f"{method} {path}: {status_code}: {message}")


class JobTimeout(TimeoutError):
    """The job did not end in time; `job` is how it was last seen."""

    def __init__(self, job: Job, timeout_s: float) -> None:
        self.job = job
        super().__init__(f"job {job.job_id} is still {job.state!r} after {timeout_s:g} s")


class MothershipClient:
    """One console, one token. `transport`: an httpx transport (e.g. httpx.ASGITransport(app) in a
    test); `timeout_s`: each request's own timeout."""

    def __init__(self, base_url: str, token: str, *, timeout_s: float = 30.0,
                 transport: httpx.BaseTransport | None = None) -> None:
        if not token or not token.strip():
            raise ValueError("token: give the console token (`mothership token create --role operator`)")
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(base_url=self.base_url + API_PREFIX, timeout=timeout_s, transport=transport,
                                  headers={"Authorization": f"Bearer {token.strip()}"})

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> MothershipClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the wire -------------------------------------------------------------------------------

    def _call(self, method: str, path: str, answer: type[M], body: BaseModel | None = None,
              params: dict[str, Any] | None = None) -> M:
        # only what the caller set is sent: the server's defaults are the request model's own
        json = None if body is None else body.model_dump(mode="json", exclude_unset=True)
        response = self._http.request(method, path, json=json,
                                      params={k: v for k, v in (params or {}).items() if v is not None})
        if response.status_code >= 400:
            try:
                content = response.json()
            except ValueError:
                content = response.text
            message = (content.get("message") or content.get("detail")) if isinstance(content, dict) else content
            raise ApiError(method, path, response.status_code, str(message), content)
        return answer.model_validate(response.json())

    # -- who, and the console's state -----------------------------------------------------------

    def health(self) -> Health:
        return self._call("GET", "/health", Health)

    def sign_in(self) -> Me:
        """Check the token: who it is and its role (ApiError 401 if it is not valid)."""
        return self._call("GET", "/auth/me", Me)

    def state(self) -> State:
        return self._call("GET", "/state", State)

    def events(self, limit: int = 100) -> list[Event]:
        return self._call("GET", "/events", Events, params={"limit": limit}).events

    def wait_until(self, predicate: Callable[[State], bool], *, timeout_s: float, what: str,
                   poll_s: float = 0.2) -> State:
        """Poll GET /state until `predicate(state)` holds; TimeoutError naming `what` otherwise."""
        deadline = time.monotonic() + timeout_s
        while True:
            state = self.state()
            if predicate(state):
                return state
            if time.monotonic() >= deadline:
                raise TimeoutError(f"waited {timeout_s:g} s for {what}: it did not happen")
            time.sleep(poll_s)

    def wait_until_ready(self, *, timeout_s: float = 120.0) -> State:
        """Until Apply would not be refused for the lab's sake: brought up, nothing blocking, E-stop clear."""
        return self.wait_until(lambda s: s.bringup.get("state") != "running" and not s.apply_blockers
                               and not s.estop.latched, timeout_s=timeout_s, what="the lab ready to apply")

    # -- cameras, selection, detection ----------------------------------------------------------

    def cameras(self) -> Cameras:
        return self._call("GET", "/cameras", Cameras)

    def wait_for_frame(self, *, after: int | None = None, timeout_s: float = 30.0, poll_s: float = 0.1) -> int:
        """The newest grabbed pair's id, once there is one (newer than pair `after`, if given). Asking
        wakes cameras that idle while no one looks: after the scene changed (a new cow), wait for a
        pair grabbed since, or a freeze pins the last pair grabbed before."""
        deadline = time.monotonic() + timeout_s
        while True:
            latest = self.cameras().latest_frame_id
            if latest is not None and (after is None or latest > after):
                return latest
            if time.monotonic() >= deadline:
                newer = "" if after is None else f" after {after}"
                raise TimeoutError(f"waited {timeout_s:g} s for a frame pair{newer}: check the cameras "
                                   "(GET /api/v1/devices)")
            time.sleep(poll_s)

    def freeze(self, frozen: bool = True, *, frame_id: int | None = None) -> Frozen:
        """Both feeds stop on one pair (the newest, or buffered pair `frame_id`); `freeze(False)` resumes."""
        body = Freeze(frozen=frozen) if frame_id is None else Freeze(frozen=frozen, frame_id=frame_id)
        return self._call("POST", "/cameras/freeze", Frozen, body)

    def select(self, frame_id: int, left: Pixels, right: Pixels, *, snap: bool = False,
               sigma_px: float | None = None) -> SelectionAnswer:
        """The eight clicks (teats 1–4 per image; None for a teat not visible in that image)."""
        fields: dict[str, Any] = {"frame_id": frame_id, "left": [None if p is None else list(p) for p in left],
                                  "right": [None if p is None else list(p) for p in right], "snap": snap}
        if sigma_px is not None:
            fields["sigma_px"] = sigma_px
        return self._call("POST", "/selection", SelectionAnswer, Selection(**fields))

    def teats(self) -> LatestSelection:
        return self._call("GET", "/teats", LatestSelection)

    def detect(self, frame_id: int | None = None, *, scene: str | None = None) -> Detection:
        """The four tips found with no clicks; its `left`/`right` pixels go into `select` as they are."""
        fields = {k: v for k, v in (("frame_id", frame_id), ("scene", scene)) if v is not None}
        return self._call("POST", "/teats/detect", Detection, DetectRequest(**fields))

    def detect_and_apply(self) -> AutoApplied:
        """Detect, select and apply with no operator (only while auto-apply is switched on)."""
        return self._call("POST", "/teats/detect_and_apply", AutoApplied)

    # -- jobs -----------------------------------------------------------------------------------

    def apply(self, selection_id: int | None = None, *, wait_for_selection: bool = False) -> Applied:
        """Apply the latest selection (`selection_id` must be it, if given). `wait_for_selection`: the
        cups are retrieved now and the next usable selection's teats go to this job (its answer's `job`)."""
        fields: dict[str, Any] = {}
        if selection_id is not None:
            fields["selection_id"] = selection_id
        if wait_for_selection:
            fields["wait_for_selection"] = True
        return self._call("POST", "/apply", Applied, Apply(**fields))

    def job(self, job_id: str) -> Job:
        return self._call("GET", f"/jobs/{job_id}", Job)

    def jobs(self, *, limit: int = 100, before: str | None = None) -> list[Job]:
        """The newest `limit` jobs (oldest first), or those before job `before`: one page of GET /jobs."""
        return self.jobs_page(limit=limit, before=before).jobs

    def jobs_page(self, *, limit: int = 100, before: str | None = None) -> Jobs:
        """A page of GET /jobs with its `total` and `next_before` (pass it as `before` for the older page)."""
        return self._call("GET", "/jobs", Jobs, params={"limit": int(limit), "before": before})

    def wait_for_job(self, job_id: str, *, timeout_s: float = 300.0, poll_s: float = 0.2,
                     until: Callable[[Job], bool] | None = None) -> Job:
        """Poll GET /jobs/{id} until it ends (done, aborted or fault) or `until(job)` holds;
        JobTimeout (with the job as last seen) after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if job.state in FINAL_JOB_STATES or (until is not None and until(job)):
                return job
            if time.monotonic() >= deadline:
                raise JobTimeout(job, timeout_s)
            time.sleep(poll_s)

    def estop(self) -> EstopAnswer:
        """Stop everything now and latch (any role)."""
        return self._call("POST", "/estop", EstopAnswer)

    def reset(self) -> ResetAnswer:
        """Clear the E-stop latch (ApiError 409 with the reason if refused)."""
        return self._call("POST", "/reset", ResetAnswer)

    # -- cows -----------------------------------------------------------------------------------

    def cow(self, tag: str) -> Cow:
        return self._call("GET", f"/cows/{tag}", Cow)

    def store_pattern(self, tag: str, tips_mm: Sequence[Sequence[float]], *, method: str | None = None) -> Cow:
        """Her teat pattern from four tips in the robot frame (stored in her own cluster frame)."""
        fields: dict[str, Any] = {"tips_mm": [list(t) for t in tips_mm]}
        if method is not None:
            fields["method"] = method
        return self._call("PUT", f"/cows/{tag}/pattern", Cow, PatternBody(**fields))

    def arrive(self, tag: str, *, hock_width_mm: float | None = None) -> Cow:
        """She is in the stall: her pattern feeds the misidentification check of the next selections."""
        body = Arrival() if hock_width_mm is None else Arrival(hock_width_mm=hock_width_mm)
        return self._call("POST", f"/cows/{tag}/arrive", Cow, body)

    # -- simulation only (404 on hardware) ------------------------------------------------------

    def sim_cow(self, seed: int, *, scene: str | None = None, upstream_mm: float | None = None) -> SimNewCow:
        """Bring in cow `seed` of the simulated herd."""
        fields = {k: v for k, v in (("seed", seed), ("scene", scene), ("upstream_mm", upstream_mm)) if v is not None}
        return self._call("POST", "/sim/cow", SimNewCow, NewCow(**fields))

    def sim_truth(self) -> SimTruth:
        return self._call("GET", "/sim/truth", SimTruth)

    def sim_projections(self, frame_id: int | None = None) -> SimProjections:
        """Where the true tips are in both images of a buffered pair: the clicks a perfect operator makes."""
        return self._call("GET", "/sim/projections", SimProjections, params={"frame_id": frame_id})
