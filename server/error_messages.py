"""What an HTTP error the framework raises says (issue 18, "Fuzzing the API": every 4xx says what to do).

Starlette and FastAPI refuse some requests before any route of ours runs, with a bare status phrase:
an unknown path (404 "Not Found", from routing or the web client's static files), a method a path
does not take (405 "Method Not Allowed"), a body that cannot be read (400 "There was an error parsing
the body"). `framework_message` turns those into the console's kind of message: the part of the request
at fault first, then what to do. Any other detail (ours: already a message) is returned as it is.
"""

from __future__ import annotations

import http

__all__ = ["framework_message"]

BODY_UNREADABLE = "There was an error parsing the body"  # fastapi/routing.py: not UTF-8, or a broken form


def _phrase(status: int) -> str | None:
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return None


def framework_message(status: int, detail: str, method: str, path: str, *, api_prefix: str = "/api/") -> str:
    """The message for an HTTP error of `status` with `detail`, raised for `method` `path`."""
    if status == 400 and detail == BODY_UNREADABLE:
        return ("body: could not be read as JSON (it must be UTF-8 text); send a JSON object with "
                "Content-Type: application/json, as /docs describes")
    if detail != _phrase(status):
        return detail
    on_api = path.startswith(api_prefix)
    if status == 404:
        if on_api:
            return f"path: no API route {path}; the routes and their methods are listed at /docs"
        return f"path: no page or file {path} in the console's web client; start at /"
    if status == 405:
        where = "/docs lists each route's methods" if on_api else "the web client's files are read with GET"
        return f"method: {method} is not allowed on {path}; {where}"
    return f"{detail}: {method} {path}"
