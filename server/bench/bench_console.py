"""The console as a user runs it: `mothership bench --only console` (the acceptance instrument).

Unlike bench_server (a special process replaying frames), this starts real `mothership serve`
processes — the installed entry point, default config, a fresh data dir, free ports, the 3D view
on — waits for them to answer GET /api/v1/health and for bring-up (homing) to finish, then
measures with light clients on 127.0.0.1 (server/bench/console_probe.py). CPU is the serve
process's whole tree (the process and all its descendants) from /proc utime+stime.

Figures (targets of the issue's table; this 2-core machine, simulation):
- render_ms_median: CPU of one 1360×1024 frame of the console's default renderer and effects, a
  cow with the effector and cups under her udder (in-process, time.process_time around one
  render — the only figure not taken from a serve process);
- idle_cpu_cores: the tree at rest — no client, no job, after bring-up;
- stream_fps_min_default: 2 MJPEG clients per camera at the default camera rate; the slowest
  client's frames/s (target 95 % of the configured rate);
- state_p99_ms: GET /api/v1/state p99 with 20 WebSocket viewers on /ws and the 4 streams;
- selection_p99_ms: POST /api/v1/selection p99 on that console (feeds frozen, true tip pixels
  from /api/v1/sim/projections, snap off as the operator page sends it; the 4 streams on);
- stream_fps_min_20fps, stream_cpu_cores_20fps: a second serve with [devices.cameras] fps = 20;
- product_cpu_cores_4_clients: a third serve in hardware mode (no world, no twins in it) — the
  cameras replay pairs rendered here (`[devices.cameras] type = "replay"`, `cache = true`: each
  image decoded once, as a camera hands over raw pixels; paced at the default rate by the lab's
  clock), the devices on TCP sockets to `mothership twin` processes started beside it (not its
  descendants, so not in its CPU; reported in extra) — with the 4 stream clients.

Every serve runs without MOTHERSHIP_* settings variables from this environment (dropped names
are in extra), so what is measured is the default config.

The host's load average is put in every figure's extra: reported, it decides nothing.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from server.bench.console_probe import (RawHttp, Served, StreamCounter, clean_environment, dump_toml, load_average,
                                        mothership_command, percentile_ms, read_mjpeg, server_phases_ms,
                                        server_time_s, tree_cpu_s)
from server.bench.registry import BenchContext, Benchmark, Figure
from server.bench.serve_process import HOST, Console, Window
from server.bench.serve_process import log as _log

BENCH = "console"
STREAM_CAMS = ("left", "left", "right", "right")  # 2 clients per camera
N_VIEWERS = 20
FAST_FPS = 20.0
# name -> (unit, target text, limit, sense): the table
SPECS: dict[str, tuple[str, str, float, str]] = {
    "idle_cpu_cores": ("cores", "<= 0.25 core", 0.25, "<="),
    "render_ms_median": ("ms", "<= 10 ms", 10.0, "<="),
    "stream_fps_min_default": ("frames/s", ">= 95 % of the configured rate", float("nan"), ">="),
    "stream_fps_min_20fps": ("frames/s", ">= 19 frames/s", 19.0, ">="),
    "stream_cpu_cores_20fps": ("cores", "<= 1.0 core", 1.0, "<="),
    "product_cpu_cores_4_clients": ("cores", "<= 0.3 core", 0.3, "<="),
    "state_p99_ms": ("ms", "<= 20 ms", 20.0, "<="),
    "selection_p99_ms": ("ms", "<= 20 ms", 20.0, "<="),
    # issue 15, item 1: the live tracker runs at camera rate; its frame → estimate latency reported
    "tracker_rate_hz": ("pairs/s", ">= 95 % of the configured camera rate", float("nan"), ">="),
    "tracker_latency_ms_median": ("ms", "reported (the executor bench models 80 ms)", float("inf"), "<="),
}


@dataclass(frozen=True)
class Plan:
    settle_s: float         # after bring-up / after clients connect, before a window opens
    rest_s: float
    stream_s: float
    state_calls: int
    state_gap_s: float
    selection_calls: int
    render_frames: int
    replay_pairs: int


def _plan(quick: bool) -> Plan:
    if quick:
        return Plan(settle_s=2.0, rest_s=8.0, stream_s=6.0, state_calls=100, state_gap_s=0.05,
                    selection_calls=40, render_frames=6, replay_pairs=3)
    return Plan(settle_s=3.0, rest_s=20.0, stream_s=15.0, state_calls=200, state_gap_s=0.05,
                selection_calls=200, render_frames=20, replay_pairs=8)


def _figure(name: str, value: float, samples: int, what: str, extra: dict[str, Any], *,
            target: str | None = None, limit: float | None = None, ok: bool = True) -> Figure:
    unit, default_target, default_limit, sense = SPECS[name]
    limit = default_limit if limit is None else limit
    if not np.isfinite(value):
        passed = None
    else:
        passed = bool(ok and (value <= limit if sense == "<=" else value >= limit))
    return Figure(BENCH, name, float(value), unit, int(samples), what, target or default_target, passed, extra)


def _not_measured(name: str, why: str, extra: dict[str, Any]) -> Figure:
    return Figure(BENCH, name, float("nan"), SPECS[name][0], 0, "not measured", SPECS[name][1], None,
                  {**extra, "not_measured": why})


# -- config files -----------------------------------------------------------------------------------

def _default_config_path() -> Path:
    from drivers.config_files import config_dir  # noqa: PLC0415

    return config_dir() / "default.toml"


def _write_config(table: dict[str, Any], path: Path) -> Path:
    text = dump_toml(table)
    if tomllib.loads(text) != table:
        raise RuntimeError(f"the TOML written for {path.name} does not read back as the table it came from")
    path.write_text(text)
    return path


# -- the renderer (in-process) ---------------------------------------------------------------------

def _render(ctx: BenchContext, plan: Plan, replay_dir: Path) -> tuple[Figure, dict[str, Any]]:
    """render_ms_median, and a folder of left/right image pairs of that scene for the replay cameras."""
    import cv2  # noqa: PLC0415

    from core.effector import EffectorConstants, folded_joints  # noqa: PLC0415
    from core.placement import plan_placement  # noqa: PLC0415
    from drivers.clock import ManualClock  # noqa: PLC0415
    from drivers.config_files import load_toml, resolve_config_path  # noqa: PLC0415
    from drivers.lab import load_lab_config  # noqa: PLC0415
    from drivers.registry import config_from_table  # noqa: PLC0415
    from drivers.sim.effector_state import FixedJointState  # noqa: PLC0415
    from drivers.sim.world_config import build_world  # noqa: PLC0415

    config = load_lab_config(None)  # config/default.toml, as `mothership serve` without --config
    world_file = config.get("sim", {}).get("world_file", "world.toml")
    world_table = load_toml(resolve_config_path(world_file))["world"]
    constants = EffectorConstants.from_mapping(load_toml(config.get("effector", {}).get("file", "effector.toml")))
    camera_table = dict(config["devices"]["cameras"])
    rate = float(camera_table.get("fps", 15.0))
    x_L, theta = folded_joints(constants)
    source = FixedJointState(np.eye(4), x_L, theta, [True] * 4)  # cups on their pads
    clock = ManualClock()
    world = build_world(world_table, clock=clock, effector=source, constants=constants)
    world.new_cow(ctx.seed)
    placement = plan_placement(world.true_tips_robot(0.0), constants)  # the effector under the udder
    source.set(T_robot_flange=placement.T_robot_flange, x_L_mm=placement.x_L_mm,
               theta_rad=[s.theta_rad for s in placement.arm_solutions])
    world.update(0.0)
    pair = config_from_table("camera", camera_table, where="devices.cameras").build(world=world)
    cpu_s: list[float] = []
    wall_s: list[float] = []
    written = 0
    shape = None
    with pair.left, pair.right:  # connect: ray maps and background caches, as the console does
        pair.render("left", 1, 0.0)
        pair.render("right", 1, 0.0)  # warm (first-frame allocations): not counted
        for index in range(plan.render_frames):
            clock.advance_s(1.0 / rate)
            t_s = clock.now_s()
            frames = {}
            for side in ("left", "right"):
                wall0, cpu0 = time.perf_counter(), time.process_time()
                frames[side] = pair.render(side, index + 2, t_s)
                cpu_s.append(time.process_time() - cpu0)
                wall_s.append(time.perf_counter() - wall0)
            shape = frames["left"].image.shape
            if written < plan.replay_pairs:
                # uncompressed (PGM/PPM): a camera hands over raw pixels; a PNG's inflate (~8-16 ms a
                # frame here) would be the replay's cost, not the product's
                suffix = ".pgm" if frames["left"].image.ndim == 2 else ".ppm"
                for side, frame in frames.items():
                    cv2.imwrite(str(replay_dir / f"{side}{written:03d}{suffix}"), frame.image)
                written += 1
    suffix = ".pgm" if shape is None or len(shape) == 2 else ".ppm"
    patterns = {side: str(replay_dir / f"{side}%03d{suffix}") for side in ("left", "right")}
    read_s = _replay_read_cpu_s(patterns["left"], 2 * written) if written else []
    median = float(np.median(cpu_s)) * 1e3
    extra = {"resolution": [int(shape[1]), int(shape[0])] if shape else None, "scene": f"cow seed {ctx.seed}, "
             "effector and 4 cups at the planned placement under the udder", "renderer": f"[devices.cameras] "
             f"{camera_table} of config/default.toml, effects of {world_file}",
             "cpu_ms_p90": round(percentile_ms(cpu_s, 90), 2), "wall_ms_median": round(percentile_ms(wall_s, 50), 2),
             "load_average_at_start": load_average()}
    figure = _figure("render_ms_median", median, len(cpu_s),
                     "CPU (time.process_time of this process around one render, in-process, not in a serve "
                     "process) of one frame of one camera, median over both cameras", extra)
    replay = {"folder": str(replay_dir), "sources": patterns, "pairs": written, "format": f"{suffix} (uncompressed)",
              "decode_cpu_ms_median": round(percentile_ms(read_s, 50), 2), "rate": rate,
              "greyscale": shape is None or len(shape) == 2}
    return figure, replay


def _replay_read_cpu_s(pattern: str, count: int) -> list[float]:
    """CPU of one read of the replaying camera driver (an image-sequence decode): the product figure's
    share that a camera delivering raw pixels would not cost."""
    from drivers.cameras.opencv_camera import OpenCvCamera  # noqa: PLC0415

    camera = OpenCvCamera("left", pattern, loop=True)
    samples = []
    with camera:
        for _ in range(count):
            started = time.process_time()
            camera.read()
            samples.append(time.process_time() - started)
    return samples


async def _sampled(window: Window, seconds: float) -> dict[str, Any]:
    """The window, plus the tree's cores in each second of it (how steady it was)."""
    window.start()
    per_s = []
    last_t, last_cpu = window.t0, window.cpu0
    end = window.t0 + seconds
    while (now := time.monotonic()) < end:
        await asyncio.sleep(min(1.0, end - now))
        t, cpu = time.monotonic(), tree_cpu_s(window.pid)
        per_s.append(round((cpu - last_cpu) / (t - last_t), 3))
        last_t, last_cpu = t, cpu
    result = window.stop()
    result["cores_per_s"] = per_s
    return result


def _streams(console: Console) -> tuple[list[StreamCounter], list[asyncio.Task]]:
    counters = [StreamCounter(cam) for cam in STREAM_CAMS]
    tasks = [asyncio.create_task(read_mjpeg(HOST, console.port, console.viewer, c)) for c in counters]
    return counters, tasks


async def _stop(tasks: list[asyncio.Task]) -> None:
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


async def _viewer(console: Console, counts: list[int], index: int, errors: list[str]) -> None:
    from websockets.asyncio.client import connect  # noqa: PLC0415

    try:
        async with connect(f"ws://{HOST}:{console.port}/api/v1/ws", max_size=2 ** 24,
                           additional_headers={"Authorization": f"Bearer {console.viewer}"}) as socket:
            async for _ in socket:
                counts[index] += 1
    except asyncio.CancelledError:
        raise
    except Exception as error:  # noqa: BLE001 - reported in the figure
        errors.append(f"{type(error).__name__}: {error}")


def _window_extra(window: dict[str, Any], camera_fps: float | None) -> dict[str, Any]:
    """What a stream window saw besides its figure: the tree's cores (each second, per thread), the bench
    clients' own CPU (they share the 2 cores), the tree's CPU per pair the cameras delivered."""
    per_pair = window["cores"] * 1e3 / camera_fps if camera_fps else float("nan")
    return {**window.get("devices", {}), "client_fps": _round(window["fps"]), "camera_fps_server": camera_fps,
            "tree_cpu_cores": round(window["cores"], 3), "tree_cpu_ms_per_pair": round(per_pair, 1),
            "cores_per_s": window.get("cores_per_s"), "threads_cores": window["threads_cores"],
            "threads_alive": window["threads_alive"], "ended_threads_cores": window["ended_threads_cores"],
            "bench_client_cores": round(window["client_cores"], 3), "window_s": round(window["seconds"], 2)}


def _devices(state: dict[str, Any]) -> dict[str, Any]:
    """Where the robot and the effector were at the end of a window (what the cameras saw)."""
    robot, effector = state.get("robot") or {}, state.get("effector") or {}
    return {"devices_at_end": {"robot_xyz_mm": robot.get("xyz_mm"), "robot_moving": robot.get("moving"),
                               "x_L_mm": effector.get("x_L_mm"), "theta_rad": effector.get("theta_rad")}}


def _round(values: list[float], digits: int = 2) -> list[float]:
    return [round(float(v), digits) for v in values]


def _stream_errors(counters: list[StreamCounter]) -> list[str]:
    return [f"{c.cam}: {e}" for c in counters for e in c.errors]


# -- the default console ---------------------------------------------------------------------------

async def _default_console(console: Console, plan: Plan, rate: float, load: list[float],
                           figures: list[Figure]) -> None:
    """Appends to `figures` as it goes: a later failure keeps what was measured."""
    base = {**console.info(), "camera_fps_configured": rate}

    await asyncio.sleep(plan.settle_s)
    _log(f"rest: {plan.rest_s:g} s, no client")
    before = console.state().get("monitor") or {}
    rest = await _sampled(Window(console.pid), plan.rest_s)
    state = console.state()
    after = state.get("monitor") or {}
    polls = {"device_samples_per_s": round((after.get("device_samples", 0) - before.get("device_samples", 0))
                                           / max(rest["seconds"], 1e-9), 2),
             "sample_hz_setting": after.get("sample_hz"), "publish_hz_setting": after.get("publish_hz")}
    figures.append(_figure("idle_cpu_cores", rest["cores"], len(rest["cores_per_s"]),
                           "CPU of the serve process tree at rest: no client connected, no job, after bring-up",
                           {**base, "window_s": round(rest["seconds"], 2), "cores_per_s": rest["cores_per_s"],
                            "threads_cores": rest["threads_cores"],
                            "cameras_at_rest": state.get("cameras"), "device_polling_at_rest": polls,
                            "load_average_at_start": load}))

    counters, streams = _streams(console)
    try:
        await asyncio.sleep(plan.settle_s)
        _log(f"4 MJPEG clients at the default {rate:g} fps: {plan.stream_s:g} s")
        window = await _sampled(Window(console.pid, counters), plan.stream_s)
        after = console.state()
        fps_hub = (after.get("cameras") or {}).get("fps")
        errors = _stream_errors(counters)
        target = 0.95 * rate
        figures.append(_figure("stream_fps_min_default", min(window["fps"]), len(window["fps"]),
                               "frames/s received by the slowest of 4 MJPEG clients (2 per camera) at the default "
                               "camera rate", {**base, **_window_extra(window, fps_hub), **_devices(after),
                                               "target_fps": round(target, 3), "errors": errors,
                                               "load_average_at_start": load},
                               target=f">= {target:g} frames/s (95 % of {rate:g})", limit=target, ok=not errors))

        _log(f"{N_VIEWERS} WebSocket viewers + 4 streams: {plan.state_calls} GET /api/v1/state")
        figures.append(await _state_p99(console, plan, counters, base, load))
        _log(f"{plan.selection_calls} POST /api/v1/selection (4 streams on)")
        figures.append(await _selection_p99(console, plan, base, load))
        _log(f"the live tracker after that selection, feeds live, 4 streams on: {plan.stream_s:g} s")
        figures.extend(await _tracking(console, plan, rate, base))
    finally:
        await _stop(streams)


async def _tracking(console: Console, plan: Plan, rate: float, base: dict[str, Any]) -> list[Figure]:
    """The live tracker's own rate and latency (GET /api/v1/state `tracking`, as the page shows them),
    sampled every 0.5 s while it follows the last selection on the live feeds."""
    rates, latencies, measured, pairs = [], [], [], []
    async with RawHttp(HOST, console.port, console.viewer) as http:
        loop = asyncio.get_running_loop()
        end = loop.time() + plan.stream_s
        while loop.time() < end:
            status, _, body, _ = await http.request("GET", "/api/v1/state")
            tracking = httpx.Response(200, content=body).json().get("tracking") or {} if status == 200 else {}
            if tracking.get("following") and tracking.get("rate_hz") is not None:
                rates.append(float(tracking["rate_hz"]))
                if tracking.get("latency_ms") is not None:
                    latencies.append(float(tracking["latency_ms"]))
                measured.append(sum(bool(m) for m in tracking.get("measured") or []))
                pairs.append(int(tracking.get("pairs") or 0))
            await asyncio.sleep(0.5)
    extra = {**base, "samples_rate_hz": _round(rates), "samples_latency_ms": _round(latencies, 1),
             "tips_measured_per_sample": measured, "pairs_measured": (pairs[-1] - pairs[0]) if len(pairs) > 1 else 0,
             "what": "the tracker's rate is over its last 30 pairs (wall), its latency the median of frame "
                     "instant → estimate (clock) over the same; 4 MJPEG streams on"}
    if not rates:
        return [_not_measured("tracker_rate_hz", "the tracker never reported following", extra),
                _not_measured("tracker_latency_ms_median", "the tracker never reported following", extra)]
    target = 0.95 * rate
    return [_figure("tracker_rate_hz", float(np.median(rates)), len(rates),
                    "pairs/s the live tracker measures after a selection (median of its reported rate)", extra,
                    target=f">= {target:g} pairs/s (95 % of {rate:g})", limit=target),
            _figure("tracker_latency_ms_median", float(np.median(latencies)) if latencies else float("nan"),
                    len(latencies), "frame instant → tracked estimate, the tracker's reported median", extra)]


async def _state_p99(console: Console, plan: Plan, counters: list[StreamCounter], base: dict[str, Any],
                     load: list[float]) -> Figure:
    counts = [0] * N_VIEWERS
    errors: list[str] = []
    viewers = [asyncio.create_task(_viewer(console, counts, i, errors)) for i in range(N_VIEWERS)]
    try:
        await asyncio.sleep(plan.settle_s)
        latencies, server_side, bad = [], [], 0
        async with RawHttp(HOST, console.port, console.viewer) as http:
            for _ in range(3):
                await http.request("GET", "/api/v1/state")  # warm the connection
            window = Window(console.pid, counters)
            window.start()
            counts0 = list(counts)
            for _ in range(plan.state_calls):
                status, headers, _, elapsed = await http.request("GET", "/api/v1/state")
                if status != 200:
                    bad += 1
                latencies.append(elapsed)
                server_side.append(server_time_s(headers))
                await asyncio.sleep(max(0.0, plan.state_gap_s - elapsed))
            result = window.stop()
        messages = [(b - a) / result["seconds"] for a, b in zip(counts0, counts)]
    finally:
        await _stop(viewers)
    p99 = percentile_ms(latencies, 99)
    return _figure("state_p99_ms", p99, len(latencies),
                   f"GET /api/v1/state p99 (one keep-alive client, one request every {plan.state_gap_s * 1e3:g} ms) "
                   f"with {N_VIEWERS} WebSocket viewers on /ws and 4 MJPEG streams",
                   {**base, "median_ms": round(percentile_ms(latencies, 50), 3),
                    "max_ms": round(max(latencies) * 1e3, 3),
                    "server_timing_p99_ms": round(percentile_ms([s for s in server_side if np.isfinite(s)], 99), 3),
                    "non_200": bad, "viewers_connected": N_VIEWERS - len(errors), "viewer_errors": errors[:5],
                    "viewer_messages_per_s": _round(messages), "stream_fps": _round(result["fps"]),
                    "tree_cpu_cores": round(result["cores"], 3), "threads_cores": result["threads_cores"],
                    "bench_client_cores": round(result["client_cores"], 3), "load_average_at_start": load},
                   ok=bad == 0 and not errors)


def _finite_pixels(pixels: list[Any]) -> list[Any]:
    return [p if p is not None and all(np.isfinite(x) for x in p) else None for p in pixels]


async def _selection_p99(console: Console, plan: Plan, base: dict[str, Any], load: list[float]) -> Figure:
    async with RawHttp(HOST, console.port, console.operator) as http:
        status, _, body, _ = await http.request("POST", "/api/v1/cameras/freeze", {"frozen": True})
        if status != 200:
            raise RuntimeError(f"freeze: HTTP {status} {body[:200]!r}")
        frame_id = httpx.Response(200, content=body).json()["frame_id"]
        status, _, body, _ = await http.request("GET", f"/api/v1/sim/projections?frame_id={frame_id}")
        if status != 200:
            raise RuntimeError(f"projections: HTTP {status} {body[:200]!r}")
        truth = httpx.Response(200, content=body).json()
        results: dict[bool, tuple[list[float], list[float], int, bytes]] = {}
        steps_ms: dict[str, list[float]] = {}  # snap off: each step's own time (Server-Timing)
        try:
            for snap in (False, True):
                selection = {"frame_id": frame_id, "left": _finite_pixels(truth["left"]),
                             "right": _finite_pixels(truth["right"]), "snap": snap}
                for _ in range(3):
                    await http.request("POST", "/api/v1/selection", selection)  # warm-up
                latencies, server_side, bad, last_error = [], [], 0, b""
                for _ in range(plan.selection_calls if not snap else max(10, plan.selection_calls // 2)):
                    status, headers, answer, elapsed = await http.request("POST", "/api/v1/selection", selection)
                    if status != 200:
                        bad, last_error = bad + 1, answer[:300]
                    latencies.append(elapsed)
                    server_side.append(server_time_s(headers))
                    if not snap:
                        for step, ms in server_phases_ms(headers).items():
                            steps_ms.setdefault(step, []).append(ms)
                results[snap] = (latencies, server_side, bad, last_error)
        finally:
            await http.request("POST", "/api/v1/cameras/freeze", {"frozen": False})
    latencies, server_side, bad, last_error = results[False]
    snapped = results[True][0]
    return _figure("selection_p99_ms", percentile_ms(latencies, 99), len(latencies),
                   "POST /api/v1/selection p99, snap off (the operator page's default), one request at a time on "
                   "the frozen pair with its true tip pixels, 4 MJPEG streams on",
                   {**base, "frame_id": frame_id, "median_ms": round(percentile_ms(latencies, 50), 3),
                    "server_timing_p99_ms": round(percentile_ms(server_side, 99), 3),
                    "steps_ms_median_p99": {step: [round(float(np.median(ms)), 3), round(float(np.percentile(ms, 99)), 3)]
                                            for step, ms in steps_ms.items()},
                    "snap_p99_ms": round(percentile_ms(snapped, 99), 3), "snap_samples": len(snapped),
                    "snap_non_200": results[True][2], "non_200": bad,
                    "last_error": last_error.decode(errors="replace"), "load_average_at_start": load},
                   ok=bad == 0)


# -- 20 fps and the product process --------------------------------------------------------------

async def _streams_only(console: Console, plan: Plan, others: list[int] = ()) -> tuple[dict[str, Any], list[str],
                                                                                          dict[str, Any] | None]:
    """Rest (a short window, only with `others`), then the 4 stream clients' window."""
    await asyncio.sleep(plan.settle_s)
    rest = await _sampled(Window(console.pid, others=others), min(plan.rest_s, 8.0)) if others else None
    counters, streams = _streams(console)
    try:
        await asyncio.sleep(plan.settle_s)
        window = await _sampled(Window(console.pid, counters, others), plan.stream_s)
        after = console.state()
        window["camera_fps_server"] = (after.get("cameras") or {}).get("fps")
        window["devices"] = _devices(after)
    finally:
        await _stop(streams)
    return window, _stream_errors(counters), rest


async def _fast_console(console: Console, plan: Plan, load: list[float]) -> list[Figure]:
    _log(f"4 MJPEG clients at {FAST_FPS:g} fps: {plan.stream_s:g} s")
    window, errors, _ = await _streams_only(console, plan)
    extra = {**console.info(), "camera_fps_configured": FAST_FPS,
             **_window_extra(window, window["camera_fps_server"]), "errors": errors, "load_average_at_start": load}
    return [_figure("stream_fps_min_20fps", min(window["fps"]), len(window["fps"]),
                    f"frames/s received by the slowest of 4 MJPEG clients (2 per camera), cameras at {FAST_FPS:g} fps",
                    extra, ok=not errors),
            _figure("stream_cpu_cores_20fps", window["cores"], len(window["cores_per_s"]),
                    f"CPU of the serve process tree streaming both cameras at {FAST_FPS:g} fps to 2 clients each",
                    extra)]


def _start_twins(work: Path, env: dict[str, str]) -> dict[str, tuple[Served, str]]:
    """One `mothership twin` per device, each on a TCP socket of its own (seeds as the in-process lab's)."""
    from drivers.config_files import project_root  # noqa: PLC0415

    devices = {"robot": ("robot", 0), "linear": ("linear", 1),
               **{f"servo_{i}": ("epos", 3) for i in range(1, 5)}}
    twins: dict[str, tuple[Served, str]] = {}
    try:
        for key, (kind, seed) in devices.items():
            served = Served([*mothership_command(), "twin", kind, "--listen", f"socket://{HOST}:0", "--seed", str(seed)],
                            cwd=project_root(), log_dir=work, name=f"twin-{key}", env=env, stdout_pipe=True)
            twins[key] = (served, "")
        for key, (served, _) in twins.items():
            twins[key] = (served, served.first_line(120.0))
    except BaseException:
        for served, _ in twins.values():
            served.close()
        raise
    return twins


def _product_config(work: Path, twins: dict[str, tuple[Served, str]], replay: dict[str, Any]) -> Path:
    from drivers.lab import PTY_TWIN_TIMEOUT_FLOOR_S  # noqa: PLC0415

    table = tomllib.loads(_default_config_path().read_text())
    table["mode"] = "hardware"
    table.pop("sim", None)
    for key, (_, url) in twins.items():
        device = table["devices"][key]
        device["port"] = url
        # these twins share the host's cores too: the read-timeout floors the lab gives its twin links
        for name, floor_s in PTY_TWIN_TIMEOUT_FLOOR_S.get(str(device.get("type")), {}).items():
            device[name] = max(float(device.get(name, 0.0)), floor_s)
    table["devices"]["cameras"] = {"type": "replay", "folder": replay["folder"], "fps": replay["rate"],
                                   "loop": True, "cache": True, "greyscale": replay["greyscale"]}
    return _write_config(table, work / "product.toml")


async def _product(console: Console, plan: Plan, twins: dict[str, tuple[Served, str]], replay: dict[str, Any],
                   load: list[float]) -> Figure:
    _log(f"product process, 4 MJPEG clients: {plan.stream_s:g} s")
    window, errors, rest = await _streams_only(console, plan, [served.pid for served, _ in twins.values()])
    extra = {**console.info(), "camera_fps_configured": replay["rate"],
             **_window_extra(window, window["camera_fps_server"]),
             "rest_cores": round(rest["cores"], 3) if rest else None,
             "twins_cores": round(window.get("others_cores", float("nan")), 3),
             "twins": {key: url for key, (_, url) in twins.items()},
             "replay": {**replay, "cameras": "[devices.cameras] type = 'replay', cache = true (decoded once), "
                        "paced by the lab's clock at fps"},
             "errors": errors, "load_average_at_start": load}
    return _figure("product_cpu_cores_4_clients", window["cores"], len(window["cores_per_s"]),
                   "CPU of the serve process tree in hardware mode (no world, no twins in it: they run as separate "
                   "`mothership twin` processes on sockets, not counted), cameras replaying rendered pairs, "
                   "4 MJPEG clients (2 per camera) at the default rate", extra)


# -- the benchmark --------------------------------------------------------------------------------

def run(ctx: BenchContext) -> list[Figure]:
    plan = _plan(ctx.quick)
    load = load_average()
    _log(f"load average at start {load}")
    figures: list[Figure] = []
    missing: dict[str, str] = {}
    default_table = tomllib.loads(_default_config_path().read_text())
    rate = float(default_table["devices"]["cameras"].get("fps", 15.0))
    with tempfile.TemporaryDirectory(prefix="mothership-bench-console-") as tmp:
        work = Path(tmp)
        replay_dir = work / "replay"
        replay_dir.mkdir()
        replay: dict[str, Any] | None = None
        try:
            _log(f"render: {plan.render_frames} instants × 2 cameras, in-process")
            figure, replay = _render(ctx, plan, replay_dir)
            figures.append(figure)
        except Exception as error:  # noqa: BLE001 - the other figures are still measured
            missing["render_ms_median"] = f"render failed: {type(error).__name__}: {error}"

        def phase(names: list[str], label: str, body) -> None:
            try:
                body(load_average())
            except Exception as error:  # noqa: BLE001
                _log(f"{label} failed: {type(error).__name__}: {error}")
                for name in names:
                    missing.setdefault(name, f"{label} failed: {type(error).__name__}: {error}")

        def default_phase(started: list[float]) -> None:
            console = Console(work, "default")
            try:
                _log(f"serve (default config) on port {console.port}; waiting for health and bring-up")
                console.wait_ready()
                console.wait_bringup()
                asyncio.run(_default_console(console, plan, rate, started, figures))
            finally:
                console.close()

        def fast_phase(started: list[float]) -> None:
            table = tomllib.loads(_default_config_path().read_text())
            table["devices"]["cameras"]["fps"] = FAST_FPS
            console = Console(work, "20fps", config=_write_config(table, work / "fps20.toml"))
            try:
                _log(f"serve (cameras at {FAST_FPS:g} fps) on port {console.port}")
                console.wait_ready()
                console.wait_bringup()
                figures.extend(asyncio.run(_fast_console(console, plan, started)))
            finally:
                console.close()

        def product_phase(started: list[float]) -> None:
            if replay is None or not replay["pairs"]:
                raise RuntimeError("no rendered pairs to replay")
            env, _ = clean_environment()
            _log("product: starting 6 `mothership twin` processes on sockets")
            twins = _start_twins(work, env)
            try:
                config = _product_config(work, twins, replay)
                console = Console(work, "product", config=config)
                try:
                    _log(f"serve (hardware mode, replay cameras) on port {console.port}")
                    console.wait_ready()
                    console.wait_bringup()
                    figures.append(asyncio.run(_product(console, plan, twins, replay, started)))
                finally:
                    console.close()
            finally:
                for served, _ in twins.values():
                    served.close()

        phase(["idle_cpu_cores", "stream_fps_min_default", "state_p99_ms", "selection_p99_ms", "tracker_rate_hz",
           "tracker_latency_ms_median"], "default console",
              default_phase)
        phase(["stream_fps_min_20fps", "stream_cpu_cores_20fps"], f"{FAST_FPS:g} fps console", fast_phase)
        phase(["product_cpu_cores_4_clients"], "product process", product_phase)
    done = {f.name for f in figures}
    for name in SPECS:
        if name not in done:
            figures.append(_not_measured(name, missing.get(name, "not reached"), {"load_average_at_start": load}))
    order = list(SPECS)
    return sorted(figures, key=lambda f: order.index(f.name))


BENCHMARKS = [Benchmark(BENCH, "the console as a user runs it: `mothership serve` CPU at rest and under the table's "
                        "client loads, stream rates, render time, /state and selection p99", run)]
