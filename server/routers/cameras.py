"""Cameras: list, MJPEG streams, single frames (JPEG/PNG from the recent-frames buffer), freeze.

Streams are latest-frame-only: each client waits for a frame newer than the one it last got and
then takes the newest; while the socket is slow the send blocks (uvicorn's flow control) and the
frames in between are skipped — the server never queues frames for a client. Each frame is
JPEG-encoded once and the bytes are shared (server/camera_hub.py).
`WS /api/v1/cameras/{cam}/ws` is the same stream as binary WebSocket messages: 8 bytes big-endian
frame id, then the JPEG.
"""

from __future__ import annotations

import asyncio
import struct
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect
from fastapi.responses import Response, StreamingResponse
from starlette.concurrency import run_in_threadpool

from server.auth import Operator, Viewer
from server.routers.deps import ServicesDep
from server.routers.ws import authenticate_ws, close_when_revoked
from server.schemas import Cameras, Freeze, Frozen, file_answer

router = APIRouter(prefix="/cameras", tags=["cameras"])
BOUNDARY = "mothershipframe"
FRAME_HEADERS = "headers X-Frame-Id, X-Timestamp-S"


def _frame_headers(pair, cam: str) -> dict[str, str]:
    frame = pair.frame(cam)
    return {"X-Frame-Id": str(pair.frame_id), "X-Timestamp-S": f"{frame.timestamp_s:.6f}", "Cache-Control": "no-store"}


@router.get("", response_model=Cameras)
def cameras(principal: Viewer, services: ServicesDep) -> dict:
    latest = services.hub.latest()
    frozen = services.hub.frozen
    items = []
    for cam in ("left", "right"):
        width, height = services.camera_size(cam)
        items.append({"name": cam, "width_px": width, "height_px": height,
                      "stream": f"/api/v1/cameras/{cam}/stream", "frame": f"/api/v1/cameras/{cam}/frame.jpg"})
    return {"cameras": items, "frozen": frozen is not None,
            "frozen_frame_id": None if frozen is None else frozen.frame_id,
            "latest_frame_id": None if latest is None else latest.frame_id,
            "buffered_frame_ids": services.hub.buffered_ids(), "fps": round(services.hub.fps(), 2)}


@router.post("/freeze", response_model=Frozen)
def freeze(body: Freeze, principal: Operator, services: ServicesDep) -> dict:
    try:
        pair = services.hub.freeze(body.frozen, body.frame_id)
    except LookupError as error:
        from server.services import BadInput

        field_name, _, message = str(error).partition(": ")
        field_name = field_name if field_name in ("frozen", "frame_id") else "frozen"
        raise BadInput(field_name, message or str(error)) from None
    frame_id = None if pair is None else pair.frame_id
    services.bus.publish("frozen", {"frozen": body.frozen, "frame_id": frame_id})
    return {"frozen": body.frozen, "frame_id": frame_id}


@router.get("/{cam}/frame.jpg", response_class=Response, responses=file_answer("image/jpeg", FRAME_HEADERS))
def frame_jpg(cam: str, principal: Viewer, services: ServicesDep,
              frame_id: Annotated[int | None, Query(ge=0)] = None) -> Response:
    services.camera(cam)
    pair = services.frame_pair(frame_id)
    return Response(services.hub.encode_jpeg(pair, cam), media_type="image/jpeg", headers=_frame_headers(pair, cam))


@router.get("/{cam}/frame.png", response_class=Response, responses=file_answer("image/png", FRAME_HEADERS))
def frame_png(cam: str, principal: Viewer, services: ServicesDep,
              frame_id: Annotated[int | None, Query(ge=0)] = None) -> Response:
    services.camera(cam)
    pair = services.frame_pair(frame_id)
    return Response(pair.encoded(cam, "png"), media_type="image/png", headers=_frame_headers(pair, cam))


@router.get("/{cam}/stream", response_class=StreamingResponse,
            responses=file_answer(f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                                           "each part has X-Frame-Id"))
async def stream(cam: str, principal: Viewer, services: ServicesDep,
                 max_frames: Annotated[int | None, Query(ge=1, le=1_000_000)] = None) -> StreamingResponse:
    """MJPEG (multipart/x-mixed-replace); `max_frames` ends the stream after that many (tests, curl)."""
    services.camera(cam)
    hub = services.hub

    async def parts():
        last_id = None
        sent = 0
        while max_frames is None or sent < max_frames:
            pair = await hub.next_pair(last_id)
            if pair is None:
                return
            data = await run_in_threadpool(hub.encode_jpeg, pair, cam)
            last_id = pair.frame_id
            header = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(data)}\r\n"
                      f"X-Frame-Id: {pair.frame_id}\r\n\r\n").encode()
            yield header + data + b"\r\n"
            sent += 1

    return StreamingResponse(parts(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


@router.websocket("/{cam}/ws")
async def stream_ws(websocket: WebSocket, cam: str) -> None:
    principal, services = await authenticate_ws(websocket, "viewer")
    if principal is None:
        return
    if cam not in ("left", "right"):
        await websocket.close(code=4422, reason="cam: unknown camera; use 'left' or 'right'")
        return
    await websocket.accept()
    hub = services.hub
    last_id = None
    receiver = asyncio.create_task(_drain(websocket))
    watcher = asyncio.create_task(close_when_revoked(websocket, services))  # a revoked token: closed (4401)
    try:
        while not receiver.done() and not watcher.done():
            pair = await hub.next_pair(last_id)
            if pair is None:
                break
            data = await run_in_threadpool(hub.encode_jpeg, pair, cam)
            last_id = pair.frame_id
            await websocket.send_bytes(struct.pack(">Q", pair.frame_id) + data)  # awaits the socket: no queue
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        receiver.cancel()
        watcher.cancel()


async def _drain(websocket: WebSocket) -> None:
    try:
        while True:
            await websocket.receive_text()
    except Exception:  # noqa: BLE001 - any receive failure means the client is gone
        return
