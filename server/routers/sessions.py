"""GET /api/v1/sessions (recorded console sessions) and GET /api/v1/sessions/{id}/export.csv."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path
from fastapi.responses import Response

from server.auth import Viewer
from server.recording import export_session_csv, list_sessions, session_exists
from server.routers.deps import ServicesDep
from server.schemas import SQLITE_INTEGER_MAX, Sessions, file_answer

router = APIRouter(prefix="/sessions", tags=["sessions"])


@router.get("", response_model=Sessions)
def sessions(principal: Viewer, services: ServicesDep) -> dict:
    return {"current": services.recorder.session_id, "sessions": list_sessions(services.db)}


@router.get("/{session_id}/export.csv", response_class=Response,
            responses=file_answer("text/csv", "one row per teat per selection, one row per other record"))
def export(session_id: Annotated[int, Path(ge=1, le=SQLITE_INTEGER_MAX, description="GET /sessions lists them")],
           principal: Viewer, services: ServicesDep) -> Response:
    if not session_exists(services.db, session_id):
        raise HTTPException(404, f"session_id: no session {session_id}")
    text = export_session_csv(services.db, session_id)
    return Response(text, media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="mothership-session-{session_id}.csv"'})
