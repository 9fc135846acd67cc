"""Sign-in: exchange a token for an HttpOnly, SameSite=Strict cookie; who am I; sign out; tokens (admin).

- `POST /auth/signin`: failed attempts are limited per client address (server/rate_limit.py): past
  `signin_max_failures` in `signin_window_s`, 429 with `Retry-After` (seconds) for every attempt.
- `POST /auth/tokens` (admin): a new token, shown once. `GET /auth/tokens` (admin): every token's id,
  name, role, created_at, revoked_at (never the token or its hash). `DELETE /auth/tokens/{id}` (admin):
  revoke it — refused at once by every request and closed on every open WebSocket within a second; it
  loses control of the robot if it held it. 404 for an unknown id; 409 for the token you are signed
  in with (so one admin token always remains: revoke it from another admin token). Revoking a token
  already revoked changes nothing (200, `revoked_now: false`).
Creations and revocations are in the audit log.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request, Response

from server.auth import Admin, Viewer
from server.control import announce
from server.routers.deps import ServicesDep
from server.schemas import (SQLITE_INTEGER_MAX, CreatedToken, Me, NewToken, Revoked, SignedOut, SignIn, TokenInfo,
                            TokenList)

router = APIRouter(prefix="/auth", tags=["auth"])


def _info(row: dict) -> TokenInfo:
    return TokenInfo(**row, active=row["revoked_at"] is None)


def _client(request: Request) -> str:
    # Behind a reverse proxy on this machine uvicorn takes the address from X-Forwarded-For (its
    # --forwarded-allow-ips default trusts loopback), so each browser is its own client here.
    return request.client.host if request.client is not None else "unknown"


@router.post("/signin", response_model=Me)
def signin(body: SignIn, request: Request, response: Response, services: ServicesDep) -> dict:
    limit, client = services.signin_limit, _client(request)
    wait_s = limit.retry_after_s(client)
    if wait_s is not None:
        raise HTTPException(429, f"signin: too many failed sign-ins from {client} ({limit.max_failures} in "
                                 f"{limit.window_s:g} s); try again in {wait_s} s", headers={"Retry-After": str(wait_s)})
    principal = services.tokens.verify(body.token.strip())
    if principal is None:
        limit.failed(client)
        raise HTTPException(401, "token: not a valid token (create one with `mothership token create`)")
    settings = services.settings
    response.set_cookie(settings.cookie_name, body.token.strip(), httponly=True, samesite="strict",
                        secure=settings.cookie_secure, path="/", max_age=30 * 24 * 3600)
    return {"name": principal.name, "role": principal.role}


@router.post("/signout", response_model=SignedOut)
def signout(response: Response, services: ServicesDep) -> dict:
    response.delete_cookie(services.settings.cookie_name, path="/", httponly=True, samesite="strict")
    return {"signed_out": True}


@router.get("/me", response_model=Me)
def me(principal: Viewer) -> dict:
    return {"name": principal.name, "role": principal.role}


@router.post("/tokens", status_code=201, response_model=CreatedToken)
def create_token(body: NewToken, principal: Admin, services: ServicesDep) -> dict:
    token, created = services.tokens.create(body.role, body.name)
    services.recorder.record("token", {"created": created.name, "role": created.role}, actor=principal.name)
    services.audit.record(principal, "token_create", target=created.token_id,
                          detail={"name": created.name, "role": created.role})
    return {"token": token, "name": created.name, "role": created.role, "id": created.token_id}


@router.get("/tokens")
def list_tokens(principal: Admin, services: ServicesDep) -> TokenList:
    return TokenList(tokens=[_info(row) for row in services.tokens.list()])


@router.delete("/tokens/{token_id}")
def revoke_token(token_id: Annotated[int, Path(ge=1, le=SQLITE_INTEGER_MAX, description="the token's id (GET /auth/tokens)")],
                 principal: Admin, services: ServicesDep) -> Revoked:
    if services.tokens.get(token_id) is None:
        raise HTTPException(404, f"token_id: no token {token_id}")
    if token_id == principal.token_id:
        raise HTTPException(409, f"token_id: {token_id} is the token you are signed in with; revoke it while "
                                 "signed in with another admin token (so one admin token always remains)")
    revoked_now = services.tokens.revoke(token_id)
    row = services.tokens.get(token_id)
    dropped = services.control.drop(token_id) if revoked_now else None
    if revoked_now:
        services.audit.record(principal, "token_revoke", target=token_id,
                              detail={"name": row["name"], "role": row["role"], "lost_control": dropped is not None})
    if dropped is not None:
        services.audit.record(principal, "control_release", target=dropped.name,
                              detail={"reason": f"token {token_id} revoked"})
        announce(services)
    return Revoked(token=_info(row), revoked_now=revoked_now, lost_control=dropped is not None)
