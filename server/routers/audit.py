"""GET /api/v1/audit?limit=&offset= (admin): the audit log, newest first (server/audit.py; issue 18).

Each entry: when, the console session, the token (id, name, role) that acted, the action (apply,
estop, reset, calibration_activate, calibration_keep, token_create, token_revoke, settings_change,
control_take, control_release), its target and details. A session's entries are also in its export
(GET /api/v1/sessions/{id}/export.csv, kind "audit").
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from server.auth import Admin
from server.routers.deps import ServicesDep
from server.schemas import SQLITE_INTEGER_MAX, AuditEntry, AuditPage

router = APIRouter(tags=["audit"])


@router.get("/audit")
def audit(principal: Admin, services: ServicesDep,
          limit: Annotated[int, Query(ge=1, le=1000, description="entries per page")] = 100,
          offset: Annotated[int, Query(ge=0, le=SQLITE_INTEGER_MAX, description="entries to skip, newest first")] = 0
          ) -> AuditPage:
    total, entries = services.audit.page(limit=limit, offset=offset)
    return AuditPage(total=total, limit=limit, offset=offset, entries=[AuditEntry(**e) for e in entries])
