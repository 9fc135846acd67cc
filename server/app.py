"""The FastAPI app factory: `create_app(settings, *, lab=None)` (issue 6; thesis §3.2.3–3.2.5).

Settings are built here (or by the caller), never at import time. The lifespan builds and
connects the lab from config (unless one is given: then its owner closes it), opens the database,
creates the first admin token, starts the camera grabber, the state monitor and the executor,
and tears them down in reverse order. Routers live in server/routers/, one per area.
"""

from __future__ import annotations

import gc
import json
import logging
from contextlib import asynccontextmanager
from importlib import metadata
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.auth import TokenStore, ensure_admin_token
from server.camera_hub import CameraHub
from server.control import ControlRefused
from server.events import EventBus, jsonable
from server.recording import Recorder
from server.services import BadInput, NoExecutorError, Services, StateMonitor
from server.settings import Settings
from server.storage.cows import CowRecords
from server.storage.recording import open_database

__all__ = ["create_app", "API_PREFIX"]

API_PREFIX = "/api/v1"
log = logging.getLogger(__name__)


def _version() -> str:
    try:
        return metadata.version("mothership")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def _build_executor(services: Services) -> Any:
    """The job executor (server/executor), if this build has it; None otherwise."""
    try:
        from server.executor import JobExecutor  # noqa: PLC0415 - optional part, imported lazily
    except ImportError:
        log.warning("server.executor is not available: apply/jobs answer 503")
        return None
    from server.storage.job_archive import JobArchive  # noqa: PLC0415

    # finished jobs beyond the newest jobs_kept_in_memory go to the database (a console that runs for weeks)
    archive = JobArchive(services.db, getattr(services.recorder, "session_id", None))
    return JobExecutor(services.lab, on_event=services.on_executor_event, on_plan=services.on_plan,
                       latch=services.estop_latch,  # one E-stop latch for the console and the executor
                       archive=archive, keep_in_memory=services.settings.jobs_kept_in_memory)


def _end_the_job_for_shutdown(services: Services) -> None:
    """SIGTERM or Ctrl-C: a running job is aborted and retracted (the executor's close, which E-stops it only if
    the retract does not end in time); a last job left unretracted is recorded for a confirmed recovery at the
    next start (server/crash_recovery.py `record_at_shutdown`)."""
    executor = services.executor
    if executor is None:
        return
    close = getattr(executor, "close", None) or getattr(executor, "stop", None)  # (a test's stand-in may only stop)
    if not callable(close):
        return
    try:
        last_job = close()
        if services.recovery is not None and isinstance(last_job, dict):
            services.recovery.record_at_shutdown(last_job)
    except Exception:  # noqa: BLE001 - shutting down must finish
        log.exception("ending the job for shutdown failed")


def _bring_up(services: Services) -> None:
    """Home the axes and go to neutral (server.executor.prepare_lab) in the background, so the
    console answers at once; apply is refused (409) until this is done."""
    import threading  # noqa: PLC0415

    def work() -> None:
        from server.executor import prepare_lab  # noqa: PLC0415

        error: Exception | None = None
        for attempt in range(1, 4):  # a link hiccup on a loaded machine should not need a restart
            try:
                done = prepare_lab(services.lab)
            except Exception as failure:  # noqa: BLE001 - reported as a fault, the console keeps running
                error = failure
                services.bringup = {"state": "running", "attempt": attempt, "error": f"{type(failure).__name__}: {failure}"}
                services.lab.clock.sleep_s(1.0)  # the lab's clock decides when to retry (ARCHITECTURE.md, "Time")
                continue
            services.bringup = {"state": "done", "attempts": attempt, "result": done}
            services.recorder.record("bringup", done)
            return
        services.bringup = {"state": "failed", "error": f"{type(error).__name__}: {error}"}
        services.fault("bringup", services.bringup["error"])

    services.bringup = {"state": "running"}
    threading.Thread(target=work, name="bring-up", daemon=True).start()


def _sim_state_keeper(lab: Any, settings: Settings) -> Any:
    """In simulation: the twins' physical state kept in the data dir (drivers/sim/physical_state.py),
    restored now if a previous run left it, so a restart after a crash finds the devices and the cups
    where they were, as hardware would. None on hardware (the devices keep their own state)."""
    if getattr(lab, "world", None) is None or lab.mode != "sim" or not {"robot", "linear"} <= set(lab.twins):
        return None
    from drivers.sim.physical_state import SimStateKeeper  # noqa: PLC0415

    keeper = SimStateKeeper(lab, settings.data_dir)
    if keeper.restore() is not None:
        print(f"mothership: simulation: the devices and cups start where {keeper.path} says they were", flush=True)
    return keeper


def _say_what_is_missing(lab: Any, devices: Any) -> None:
    """One line per thing the console starts without (no traceback: these are states, not crashes)."""
    if getattr(lab, "calibration_error", None):
        print(f"mothership: no active calibration: {lab.calibration_error}; Apply is refused until one is made "
              "and activated on the calibration page", flush=True)
    for status in devices.not_connected():
        print(f"mothership: device {status.name} disconnected: {status.error}; fix: {status.fix} "
              "(retried in the background; Reconnect on the setup page tries now)", flush=True)


def _message(errors: list[dict[str, Any]]) -> str:
    parts = []
    for error in errors:
        if error.get("type") == "json_invalid":  # loc is ["body", <character position>], not a field
            at = [p for p in error.get("loc", ()) if p != "body"]
            parts.append(f"body: not valid JSON{f' at character {at[0]}' if at else ''} "
                         f"({error.get('msg', 'invalid')}); send a JSON object")
            continue
        loc = [str(p) for p in error.get("loc", ()) if p not in ("body", "query", "path")]
        field = ""
        for p in loc:
            if p.isdigit():
                field += f"[{p}]"
            elif p.isidentifier():
                field += f".{p}" if field else p
            else:  # a key that is no name (empty, spaces, dots, colons): quoted, so the message stays readable
                field += f"[{json.dumps(p)}]"
        parts.append(f"{field or 'body'}: {error.get('msg', 'invalid')}")
    return "; ".join(parts)


def create_app(settings: Settings | None = None, *, lab: Any = None, executor: Any = "auto",
               freeze_gc: bool = False) -> FastAPI:
    """The console app. `lab`: an already built lab (connected here if needed; its owner closes
    it). `executor`: "auto" builds server.executor.JobExecutor if present; None disables it; or give one."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        own_lab = lab is None
        the_lab = lab
        if the_lab is None:
            from drivers.lab import build_lab  # noqa: PLC0415

            # Ports opened by each device's connect() and a missing calibration tolerated: the console
            # starts with whatever is missing and says what (issue 19); a malformed config still fails here.
            the_lab = build_lab(settings.config, open_ports=False, require_calibration=False)
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        db = open_database(settings.data_dir / "mothership.sqlite")
        services: Services | None = None
        try:
            from server.devices import DeviceSupervisor  # noqa: PLC0415

            sim_state = _sim_state_keeper(the_lab, settings)  # restored before any driver talks to a twin
            devices = DeviceSupervisor(the_lab)
            devices.connect_all()  # never raises: a device that does not open is shown disconnected, and retried
            _say_what_is_missing(the_lab, devices)
            tokens = TokenStore(db)
            admin_path = ensure_admin_token(tokens, settings.data_dir)
            if admin_path is not None:
                print(f"mothership: first start: an admin token is in {admin_path} (mode 0600)", flush=True)
            bus = EventBus()
            recorder = Recorder(db, mode=the_lab.mode)
            hub = CameraHub(the_lab.stereo, capacity=settings.frame_buffer, jpeg_quality=settings.jpeg_quality,
                             min_period_s=settings.camera_min_period_s, idle_after_s=settings.camera_idle_after_s)
            services = Services(settings=settings, lab=the_lab, db=db, tokens=tokens, cows=CowRecords(db),
                                recorder=recorder, hub=hub, bus=bus, admin_token_path=admin_path, version=_version())
            hub.on_fault = services.fault
            services.sim_state = sim_state
            from server.device_watch import bring_up_when_connected, on_device_change  # noqa: PLC0415

            services.devices = devices
            devices.busy = lambda: bool(services.executor is not None and services.executor.state().get("busy"))
            devices.on_change = lambda name, old, status: on_device_change(services, name, old, status)
            from server.calibration_service import calibration_service  # noqa: PLC0415 - issue 7: restore the
            calibration_service(services)  # active calibration and its stale flag before anything moves
            if executor == "auto":
                services.executor = _build_executor(services)
            else:
                services.executor = executor
                if executor is not None and getattr(executor, "latch", None) is not None:
                    services.estop_latch = executor.latch  # its latch is the console's: one latch
            if settings.viser_port is not None:
                services.scene3d = _start_scene(the_lab, settings)
            from server.live_tracking import LiveTracking  # noqa: PLC0415

            if the_lab.platform.rotary:  # a turning parlour: its axis from config, its ω from the encoder
                from drivers.platform import PlatformModel  # noqa: PLC0415

                services.platform = PlatformModel(the_lab.platform, the_lab.robot, the_lab.clock)
            services.live = LiveTracking(hub, lambda: services.lab.rig, the_lab.clock,
                                         search_radius_px=settings.tracking_search_radius_px,
                                         lost_limit_s=settings.tracking_lost_limit_s,
                                         on_update=services.draw_tracked_tips,
                                         carry=None if services.platform is None else services.platform.carry,
                                         # the tips' kind as the detector's: asked at each selection
                                         scene=lambda: services.settings.detect_scene)
            services.monitor = StateMonitor(services)
            from server.crash_recovery import CrashRecovery  # noqa: PLC0415 - issue 18: jobs a crash interrupted

            services.recovery = CrashRecovery(services)
            services.recovery.check_at_start()  # latches "recovery needed" before anything could move
            if services.executor is not None and settings.bring_up and not services.recovery.needed:
                bring_up_when_connected(services)  # at once, or when the last motion device connects
            if sim_state is not None:
                sim_state.start()
            hub.start()
            devices.start()
            services.live.start()
            services.monitor.start()
            app.state.services = services
            if freeze_gc:
                # What start-up built (the world, the renderer's caches, viser, the drivers) lives as long as
                # the process: moved out of the cyclic collector's sight, a full collection no longer walks
                # ~150k objects (a 100+ ms pause of every thread, measured in selection latencies). Only for
                # a process that serves one app: frozen objects are never collected (refcounting still frees).
                gc.collect()
                gc.freeze()
            yield
        finally:
            if services is not None:
                _end_the_job_for_shutdown(services)  # first: the retract needs the devices and their supervisor
                if services.devices is not None:
                    services.devices.stop()
                if services.monitor is not None:
                    services.monitor.stop()
                services.hub.stop()
                for part in (services.live, services.scene3d):  # (the executor was closed first, above)
                    stop = getattr(part, "close", None) or getattr(part, "stop", None)
                    if stop is not None:
                        try:
                            stop()
                        except Exception:  # noqa: BLE001 - shutting down must finish
                            log.exception("stopping %r failed", part)
                if services.sim_state is not None:
                    services.sim_state.stop()  # the devices' final state, for the next start
                try:
                    services.recorder.close()
                except Exception:  # noqa: BLE001
                    pass
            db.close()
            if own_lab:
                the_lab.close()

    app = FastAPI(title="Mothership operator console", version=_version(), lifespan=lifespan,
                  description="REST API v1 of the Mothership console (issue 6). Sign in with a bearer token.")
    app.state.settings = settings
    from server.timing import ServerTimingMiddleware  # noqa: PLC0415

    from server.body_limit import BodyLimitMiddleware  # noqa: PLC0415

    app.add_middleware(BodyLimitMiddleware)
    app.add_middleware(ServerTimingMiddleware)
    from server.security_headers import SecurityHeadersMiddleware  # noqa: PLC0415

    def viser_port() -> int | None:  # the 3D view the operator page embeds (its frame-src)
        services = getattr(app.state, "services", None)
        scene = None if services is None else services.scene3d
        return None if scene is None else getattr(scene, "port", None)

    app.add_middleware(SecurityHeadersMiddleware, viser_port=viser_port)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = jsonable([{k: (v.removeprefix("Value error, ") if k == "msg" and isinstance(v, str) else v)
                            for k, v in e.items() if k in ("loc", "msg", "type")} for e in exc.errors()])
        return JSONResponse(status_code=422, content={"detail": errors, "message": _message(errors)})

    @app.exception_handler(BadInput)
    async def bad_input(request: Request, exc: BadInput) -> JSONResponse:
        return JSONResponse(status_code=422, content={
            "detail": [{"loc": [exc.field], "msg": exc.message, "type": "value_error"}],
            "message": f"{exc.field}: {exc.message}"})

    @app.exception_handler(ControlRefused)
    async def control_refused(request: Request, exc: ControlRefused) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc), "message": str(exc),
                                                      "control": {"holder": exc.holder.as_json()}})

    @app.exception_handler(NoExecutorError)
    async def no_executor(request: Request, exc: NoExecutorError) -> JSONResponse:
        return JSONResponse(status_code=503, content={"detail": str(exc), "message": str(exc)})

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        # A bug, not bad input: the operator sees it as a fault (recorded), the server keeps running.
        message = f"{request.method} {request.url.path}: {type(exc).__name__}: {exc}"
        services = getattr(request.app.state, "services", None)
        if services is not None:
            services.fault("server", message)
        log.error("unhandled error in %s", message, exc_info=exc)
        return JSONResponse(status_code=500, content={"detail": message, "message": message})

    # Starlette's HTTPException (FastAPI's is a subclass): also the framework's own refusals (an unknown path,
    # a method a route does not take, an unreadable body), whose bare status phrase becomes a message.
    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        detail = exc.detail
        message = detail if isinstance(detail, str) else str(detail)
        if not isinstance(exc, HTTPException):  # raised by Starlette or FastAPI, not by a router of ours
            from server.error_messages import framework_message  # noqa: PLC0415

            detail = message = framework_message(exc.status_code, message, request.method, request.url.path)
        return JSONResponse(status_code=exc.status_code, headers=getattr(exc, "headers", None),
                            content={"detail": detail, "message": message})

    from server.routers import (auth, cameras, cows, detect, epipolar, estop, health, jobs, selection,  # noqa: PLC0415
                                sessions, sim, state, ws)

    for module in (health, auth, cameras, selection, detect, epipolar, jobs, estop, state, cows, sim, sessions, ws):
        app.include_router(module.router, prefix=API_PREFIX)
    from server.routers import calibration, devices, experiments, setup  # noqa: PLC0415 - issue 7/8 pages, issue 19

    for module in (calibration, experiments, devices, setup):
        app.include_router(module.router, prefix=API_PREFIX)
    from server.routers import auto_apply  # noqa: PLC0415 - issue 17: detect and apply with no operator, opt-in
    app.include_router(auto_apply.router, prefix=API_PREFIX)
    from server.routers import audit, control, recovery  # noqa: PLC0415 - issue 18: control, audit, crashes
    for module in (control, audit, recovery):
        app.include_router(module.router, prefix=API_PREFIX)
    from server.openapi_document import complete_openapi  # noqa: PLC0415 - links (selection → apply → job,
    complete_openapi(app)  # E-stop → reset) and the console's error bodies in /openapi.json

    from drivers.config_files import web_dir  # noqa: PLC0415

    app.mount("/", StaticFiles(directory=web_dir(), html=True, check_dir=False), name="web")
    return app


def _start_scene(lab: Any, settings: Settings) -> Any:
    try:
        from server.scene3d import Scene3D  # noqa: PLC0415 - optional, heavy
    except ImportError:
        log.warning("server.scene3d is not available: no 3D view")
        return None
    try:
        scene = Scene3D(lab, host=settings.host, port=settings.viser_port)
        scene.start()
        return scene
    except Exception:  # noqa: BLE001 - the console runs without its 3D view
        log.exception("the viser 3D view could not start")
        return None
