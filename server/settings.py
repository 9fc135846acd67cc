"""The server's settings (pydantic-settings): built by the app factory or `mothership serve`, never at import.

Environment variables `MOTHERSHIP_<FIELD>` override the defaults (e.g. `MOTHERSHIP_DATA_DIR`);
explicit keyword arguments override both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MOTHERSHIP_", extra="forbid")

    data_dir: Path = Field(default=Path("data"), description="SQLite database, admin token, recordings")
    calibration_dir: Path | None = Field(default=None, description="named calibrations (OpenCV YAML) and "
                                         "captured pairs (PNG); None: <data_dir>/calibrations")
    config: Path | None = Field(default=None, description="lab config TOML (None: config/default.toml)")
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    viser_port: int | None = Field(default=None, ge=0, le=65535, description="None: no 3D scene")
    allow_remote: bool = False

    # cameras
    frame_buffer: int = Field(default=32, ge=2, le=1000, description="recent frame pairs kept for frame_id look-ups")
    jpeg_quality: int = Field(default=80, ge=10, le=100)
    camera_min_period_s: float = Field(default=0.0, ge=0, le=60, description="rest between grabs (0: as fast as "
                                       "the cameras deliver; tests raise it to spare the CPU)")
    camera_idle_after_s: float | None = Field(default=2.0, gt=0, le=3600, description=(
        "stop grabbing (in simulation: rendering) this many wall seconds after the last consumer "
        "(a stream, a selection, the live tracker) asked for a frame; null: grab always"))

    # selection (thesis §3.2.4: triangulate the clicked pair, transform to the robot frame)
    # "midpoint" is Bouguet's stereo_triangulation.m, what the thesis's LabVIEW system ran (§3.2.3) and
    # core.triangulation's default; "optimal" (reprojection-error minimum) iterates on snapped/noisy
    # clicks and measured ~3x slower with long tails (p99 ~90 ms vs ~6 ms here), so it is opt-in.
    selection_method: Literal["midpoint", "dlt", "optimal"] = "midpoint"
    sigma_px: float = Field(default=0.5, gt=0, description="1-sigma click uncertainty, pixels")
    clearance_mm: float = Field(default=30.0, ge=0, description="cups start this far below the lowest tip (core.placement)")
    snap_radius_px: float = Field(default=12.0, gt=0)
    detect_scene: Literal["lab", "parlour"] = Field(default="lab", description=(
        "what POST /api/v1/teats/detect looks for when a request names no scene: \"lab\" the dummy rig's "
        "and the lab herd's teats with a dark hole at the tip, \"parlour\" real-looking rounded teats "
        "with no hole (core/vision/teat_candidates.py)"))

    # live teat tracking (server/live_tracking.py): the tips measured again in every new pair
    tracking_search_radius_px: float = Field(default=10.0, gt=0, le=100, description="how far from its "
                                             "predicted pixel a tip's hole is looked for")
    tracking_lost_limit_s: float = Field(default=0.5, gt=0, le=60, description="a tip not measured for longer "
                                         "is lost too long: Apply is refused, a job's approach aborts")

    # jobs
    bring_up: bool = Field(default=True, description="home the axes and go to neutral at start (executor)")
    schedule: str = Field(default="overlapped", description="the executor's schedule: overlapped or sequential")
    jobs_kept_in_memory: int = Field(default=200, ge=1, le=100_000, description="the newest jobs the executor "
                                     "keeps in memory; older finished ones are read back from the database")

    # monitoring
    state_hz: float = Field(default=5.0, gt=0, le=200, description="device sampling rate with no job running "
                            "(while one runs: job_state_hz); each sample is ~8 serial round trips")
    idle_state_hz: float = Field(default=2.0, gt=0, le=200, description="WS state rate with no job running")
    job_state_hz: float = Field(default=12.0, ge=10, le=200, description="WS state rate while a job runs "
                                "(≥ 10; 12 leaves room for a loaded machine's jitter)")

    cookie_name: str = "mothership_token"
    cookie_secure: bool = False  # loopback HTTP by default; set True behind TLS

    # access (issue 18)
    signin_max_failures: int = Field(default=10, ge=1, le=10_000, description="failed sign-ins a client may "
                                     "make in signin_window_s before it is refused (429 with Retry-After)")
    signin_window_s: float = Field(default=60.0, gt=0, le=86_400, description="the sign-in limit's window")
    ws_allowed_origins: list[str] = Field(default_factory=list, description=(
        "origins (scheme://host[:port]) besides the console's own whose pages may open its WebSockets; "
        "a WebSocket with any other Origin header is closed (1008)"))

    @field_validator("ws_allowed_origins")
    @classmethod
    def _origins(cls, value: list[str]) -> list[str]:
        origins = []
        for index, origin in enumerate(value):
            parsed = urlsplit(origin.strip())
            if parsed.scheme not in ("http", "https") or not parsed.hostname or parsed.path not in ("", "/") \
                    or parsed.query or parsed.fragment or parsed.username:
                raise ValueError(f"[{index}] {origin!r}: expected an origin like https://console.example:8443")
            origins.append(f"{parsed.scheme}://{parsed.netloc.lower()}")
        return origins
