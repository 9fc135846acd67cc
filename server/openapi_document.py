"""The OpenAPI document's two additions to what FastAPI generates (issue 18, "Fuzzing the API").

1. Links between operations: a link says "this answer's field feeds that operation", so a client (or
   schemathesis' stateful test, tests/server/api/test_schema_fuzz.py) can follow the workflow
   selection → apply → the job, apply → E-stop → reset, from the document alone. FastAPI has no link
   syntax of its own. Links name their target by operationId, looked up from the target's path and
   method, so renaming a route function cannot leave a link pointing at nothing (an unknown target
   fails at the first `app.openapi()`, i.e. in the tests).
2. The console's error bodies (server.schemas.ErrorBody, shaped by server/app.py's handlers): every
   error has `message` (the field at fault first: `left[2]: …`) and `detail`. FastAPI documents a 422
   as its bare HTTPValidationError ({detail: [...]}), which is neither complete (no `message`) nor
   always true (a 422 the console's state gives, e.g. `plan: …`, has the text as its `detail`).

`app.openapi()` (what /openapi.json serves) is completed here, in one place, once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["Link", "LINKS", "complete_openapi", "link_operations", "document_errors"]


@dataclass(frozen=True)
class Link:
    """`source` (method, path) answering `status` links, as `name`, to `target` (method, path)."""

    source: tuple[str, str]
    status: str
    name: str
    target: tuple[str, str]
    description: str
    parameters: dict[str, str] = field(default_factory=dict)   # target parameter → runtime expression
    request_body: dict[str, str] | None = None                 # target body fields → runtime expressions


LINKS: tuple[Link, ...] = (
    Link(("post", "/api/v1/selection"), "200", "ApplyThisSelection", ("post", "/api/v1/apply"),
         "apply the cups to the teats of this selection (refused unless it is the latest one)",
         request_body={"selection_id": "$response.body#/selection_id"}),
    Link(("post", "/api/v1/apply"), "202", "TheJob", ("get", "/api/v1/jobs/{job_id}"),
         "the job this apply started: its steps, timings and per-cup outcome",
         parameters={"job_id": "$response.body#/job_id"}),
    Link(("post", "/api/v1/apply"), "202", "StopTheJob", ("post", "/api/v1/estop"),
         "stop the job (and everything else) and latch the E-stop"),
    Link(("post", "/api/v1/estop"), "200", "Reset", ("post", "/api/v1/reset"),
         "clear the latch once the cause is dealt with (the operator in control)"),
)

# The console's error bodies, as server/app.py's exception handlers shape them.
VALIDATION_ERROR_REF = "#/components/schemas/ValidationError"  # FastAPI's {loc, msg, type}
ERROR_SCHEMAS: dict[str, dict[str, Any]] = {
    "ErrorBody": {
        "title": "ErrorBody", "type": "object", "required": ["detail", "message"],
        "description": "Every error (server.schemas.ErrorBody): `message` says what is wrong and what to do, "
                       "the field at fault first where there is one; `detail` is the same text, FastAPI's list "
                       "of {loc, msg, type} for bad input, or the refusal's structure.",
        "properties": {"message": {"type": "string", "title": "Message"}, "detail": {"title": "Detail"}},
    },
    "UnprocessableBody": {
        "title": "UnprocessableBody", "type": "object", "required": ["detail", "message"],
        "description": "A 422: `message` starts with the field at fault (`left[2]: …`, `frame_id: …`) or the "
                       "console state that refuses the request (`selection: …`, `plan: …`); `detail` is the list "
                       "of {loc, msg, type}, or the same text.",
        "properties": {"message": {"type": "string", "title": "Message"},
                       "detail": {"title": "Detail", "anyOf": [{"type": "array", "items": {"$ref": VALIDATION_ERROR_REF}},
                                                               {"type": "string"}]}},
    },
}


def _operation(document: dict[str, Any], method: str, path: str) -> dict[str, Any]:
    try:
        return document["paths"][path][method]
    except KeyError:
        raise ValueError(f"OpenAPI link: no operation {method.upper()} {path} in the document") from None


def link_operations(document: dict[str, Any], links: tuple[Link, ...] = LINKS) -> dict[str, Any]:
    """Add `links` to the responses of `document` (an OpenAPI 3 dict), in place; returns it."""
    for link in links:
        source = _operation(document, *link.source)
        target_id = _operation(document, *link.target).get("operationId")
        if not target_id:
            raise ValueError(f"OpenAPI link {link.name}: {link.target[0].upper()} {link.target[1]} has no operationId")
        response = source.setdefault("responses", {}).setdefault(link.status, {"description": "Successful Response"})
        entry: dict[str, Any] = {"operationId": target_id, "description": link.description}
        if link.parameters:
            entry["parameters"] = dict(link.parameters)
        if link.request_body is not None:
            entry["requestBody"] = dict(link.request_body)
        response.setdefault("links", {})[link.name] = entry
    return document


def document_errors(document: dict[str, Any]) -> dict[str, Any]:
    """Every operation's 422 as the console's UnprocessableBody and its other 4xx as ErrorBody, in place."""
    schemas = document.setdefault("components", {}).setdefault("schemas", {})
    schemas.update(ERROR_SCHEMAS)
    for operations in document.get("paths", {}).values():
        for operation in operations.values():
            responses = operation.setdefault("responses", {})
            if "422" in responses:
                responses["422"] = {"description": "Unprocessable: the field at fault, or the state that refuses it",
                                    "content": {"application/json": {
                                        "schema": {"$ref": "#/components/schemas/UnprocessableBody"}}}}
            responses.setdefault("4XX", {"description": "Refused: what is wrong and what to do",
                                         "content": {"application/json": {
                                             "schema": {"$ref": "#/components/schemas/ErrorBody"}}}})
    return document


def complete_openapi(app: Any) -> None:
    """Make `app.openapi()` (FastAPI's cached generator) return the document with LINKS and the
    console's error bodies added."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            document = generate()  # FastAPI caches the document it builds in app.openapi_schema
            link_operations(document)
            document_errors(document)
        return app.openapi_schema

    app.openapi = openapi
