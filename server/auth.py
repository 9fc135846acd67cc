"""Access: bearer tokens with roles viewer < operator < admin, stored hashed in SQLite (issue 6).

A token is 32 random bytes (URL-safe base64, prefixed `ms_`); the database keeps only its SHA-256
(a random 256-bit secret needs no salt or slow hash: there is nothing to guess). A request carries
it as `Authorization: Bearer <token>` or in the HttpOnly cookie set by `POST /api/v1/auth/signin`;
a WebSocket may also give `?token=`. No valid token → 401; a role too low → 403.

CSRF (issue 18): a request signed in by the cookie (no Bearer header) with a method that changes
something (POST, PUT, PATCH, DELETE) must also carry the header `X-Mothership-Request` (any value;
the pages send `1`), else 403 naming it. Another site can make a browser send the cookie (were
SameSite=Strict not honoured) but not a custom header without this server's CORS consent, which it
never gives. Bearer-token clients are not affected: a header token is never sent by a browser on its own.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status

from server.storage.database import Database

__all__ = ["ROLES", "Principal", "TokenStore", "require_role", "ensure_admin_token", "token_from_request",
           "ADMIN_TOKEN_FILE", "CSRF_HEADER", "Viewer", "Operator", "Admin"]

ROLES = ("viewer", "operator", "admin")  # ascending
ADMIN_TOKEN_FILE = "admin-token"
CSRF_HEADER = "X-Mothership-Request"
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


@dataclass(frozen=True)
class Principal:
    token_id: int
    name: str
    role: str

    def has(self, role: str) -> bool:
        return ROLES.index(self.role) >= ROLES.index(role)


def _hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def _check_role(role: str) -> str:
    if role not in ROLES:
        raise ValueError(f"role: expected one of {', '.join(ROLES)}, got {role!r}")
    return role


class TokenStore:
    """Tokens in the `access_tokens` table (server/storage/recording.py).

    `verify` remembers a valid token for `cache_s` seconds (a request must not wait on SQLite);
    `revoke` clears the memory, so a revoked token stops working at once in this process."""

    def __init__(self, db: Database, *, cache_s: float = 5.0) -> None:
        self.db = db
        self.cache_s = float(cache_s)
        self._cache: dict[str, tuple[float, Principal]] = {}

    def create(self, role: str, name: str | None = None) -> tuple[str, Principal]:
        """A new token (returned once, in clear) and who it signs in as."""
        _check_role(role)
        name = (name or role).strip() or role
        if len(name) > 64:
            raise ValueError("name: at most 64 characters")
        token = "ms_" + secrets.token_urlsafe(32)
        with self.db.transaction() as conn:
            cursor = conn.execute(
                "INSERT INTO access_tokens (name, role, token_hash, created_at) VALUES (?, ?, ?, ?)",
                (name, role, _hash(token), datetime.now(UTC).isoformat(timespec="seconds")),
            )
        return token, Principal(int(cursor.lastrowid), name, role)

    def verify(self, token: str | None) -> Principal | None:
        if not token or len(token) > 200:
            return None
        digest = _hash(token)
        cached = self._cache.get(digest)
        now = time.monotonic()
        if cached is not None and now - cached[0] < self.cache_s:
            return cached[1]
        with self.db.reading() as conn:
            row = conn.execute(
                "SELECT id, name, role, token_hash FROM access_tokens WHERE token_hash = ? AND revoked_at IS NULL",
                (digest,),
            ).fetchone()
        if row is None or not hmac.compare_digest(row["token_hash"], digest):
            self._cache.pop(digest, None)
            return None
        principal = Principal(int(row["id"]), row["name"], row["role"])
        if len(self._cache) > 1000:
            self._cache.clear()
        self._cache[digest] = (now, principal)
        return principal

    def revoke(self, token_id: int) -> bool:
        self._cache.clear()
        with self.db.transaction() as conn:
            cursor = conn.execute("UPDATE access_tokens SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL",
                                  (datetime.now(UTC).isoformat(timespec="seconds"), int(token_id)))
        return cursor.rowcount > 0

    def get(self, token_id: int) -> dict | None:
        """One token's record (id, name, role, created_at, revoked_at; never its hash), or None."""
        with self.db.reading() as conn:
            row = conn.execute("SELECT id, name, role, created_at, revoked_at FROM access_tokens WHERE id = ?",
                               (int(token_id),)).fetchone()
        return None if row is None else dict(row)

    def count(self) -> int:
        with self.db.reading() as conn:
            return int(conn.execute("SELECT COUNT(*) FROM access_tokens").fetchone()[0])

    def list(self) -> list[dict]:
        with self.db.reading() as conn:
            rows = conn.execute("SELECT id, name, role, created_at, revoked_at FROM access_tokens ORDER BY id").fetchall()
        return [dict(row) for row in rows]


def ensure_admin_token(store: TokenStore, data_dir: Path) -> Path | None:
    """On first start (no token at all) create an admin token and write it to
    `<data_dir>/admin-token`, mode 0600, created with that mode so it is never readable by others.
    Returns the file's path when it wrote one, else None."""
    if store.count() > 0:
        return None
    token, _ = store.create("admin", "admin")
    path = Path(data_dir) / ADMIN_TOKEN_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()  # a stale file from another database; it cannot be valid here
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w") as handle:
        handle.write(token + "\n")
    os.chmod(path, 0o600)  # the umask cannot widen it, but say it explicitly
    return path


def token_and_source(request: Request | WebSocket, cookie_name: str) -> tuple[str | None, str | None]:
    """(the token, where it came from: "bearer", "cookie" or "query"), or (None, None)."""
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip(), "bearer"
    cookie = request.cookies.get(cookie_name)
    if cookie:
        return cookie, "cookie"
    if isinstance(request, WebSocket):
        token = request.query_params.get("token")
        if token:
            return token, "query"
    return None, None


def token_from_request(request: Request | WebSocket, cookie_name: str) -> str | None:
    return token_and_source(request, cookie_name)[0]


async def current_principal(request: Request) -> Principal:
    # async: runs on the event loop, not the thread pool (a cached hash look-up, no I/O usually)
    services = request.app.state.services
    token, source = token_and_source(request, services.settings.cookie_name)
    principal = services.tokens.verify(token)
    if principal is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "sign in: give a valid token (Authorization: Bearer "
                            "<token>, or the cookie from POST /api/v1/auth/signin)",
                            headers={"WWW-Authenticate": "Bearer"})
    if source == "cookie" and request.method not in SAFE_METHODS and not request.headers.get(CSRF_HEADER, "").strip():
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            f"{CSRF_HEADER}: a {request.method} signed in by the cookie must carry the header "
                            f"{CSRF_HEADER}: 1 (the console's pages send it; API clients sign in with "
                            "Authorization: Bearer)")
    return principal


def require_role(role: str):
    """A dependency: the signed-in principal, 403 if its role is below `role`."""
    _check_role(role)

    async def dependency(principal: Annotated[Principal, Depends(current_principal)]) -> Principal:
        if not principal.has(role):
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"this needs the {role} role; you are signed in as {principal.role}")
        return principal

    dependency.__name__ = f"require_{role}"
    return dependency


Viewer = Annotated[Principal, Depends(require_role("viewer"))]
Operator = Annotated[Principal, Depends(require_role("operator"))]
Admin = Annotated[Principal, Depends(require_role("admin"))]
