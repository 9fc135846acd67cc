"""Fuzzing the console's HTTP API from its OpenAPI schema (issue 18, "Fuzzing the API").

schemathesis draws requests from the console's own /openapi.json and sends them to the real console:
uvicorn on a loopback port (tests/real_console.py) over a real simulated lab (drivers on ptys to the
twins, rendered cameras) and a real SQLite file. Every request carries a Bearer token: the admin's
for the routes that need the admin role, an operator's for every other one.

What every answer must do (SCHEMATHESIS_CONFIG's checks plus `errors_name_the_field`):
- never a 5xx;
- a 4xx is the console's error body (server.schemas.ErrorBody: `message`, `detail`); a 422 names the
  field or parameter at fault first (`left[2]: …`, FastAPI's {loc, msg, type} list in `detail`), or the
  console state that refuses it (`selection: no selection yet: POST /api/v1/selection first`); any
  other 4xx (401/403/404/405/409/413/429) says what is wrong and what to do, never a bare status phrase;
- a request that breaks the schema (schemathesis' negative cases) is refused with a 4xx;
- an answer conforms to the response model its route declares, and its status and content type to the
  document (server/openapi_document.py documents the console's error bodies: 422 and 4XX).
The examples under "what the fuzzer found" are the findings, one request each, with their fixes.

Bounded so `make test` stays near 15 minutes: FUZZ_EXAMPLES generated cases per operation (plus
schemathesis' deterministic coverage cases: boundaries, missing and wrong-typed fields), and
STATEFUL_SCENARIOS × STATEFUL_STEPS for the stateful run. MOTHERSHIP_FUZZ_EXAMPLES /
MOTHERSHIP_FUZZ_SCENARIOS raise them for a longer hunt.

The stateful run follows the document's links (server/openapi_document.py: selection → apply → the job,
apply → E-stop → reset) and two links this test adds to its own copy of the document (the simulated
cow's true projections → a selection, reset → the projections again; test-only use of the truth), so
the fuzzer reaches apply with valid clicks as well as with the invalid ones it mostly makes.
"""

from __future__ import annotations

import copy
import http
import json
import os
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import requests
import schemathesis  # the test extra (pyproject.toml, requirements.lock)
from hypothesis import HealthCheck, Phase, settings
from schemathesis.generation.stateful import run_state_machine_as_test

from server.openapi_document import Link, link_operations
from tests.hypothesis_printer import schemathesis_printer
from tests.real_console import real_console
from tests.waiting import wait_for

pytestmark = pytest.mark.slow

FUZZ_EXAMPLES = int(os.environ.get("MOTHERSHIP_FUZZ_EXAMPLES", "4"))      # generated cases per operation
STATEFUL_SCENARIOS = int(os.environ.get("MOTHERSHIP_FUZZ_SCENARIOS", "15"))  # state machine runs
STATEFUL_STEPS = 10                                                          # steps per run at most
# Unset: derandomized, the same cases every run (a failure in `make test` is reproducible); a number:
# another draw, for a hunt (MOTHERSHIP_FUZZ_SEED=7 MOTHERSHIP_FUZZ_EXAMPLES=50 pytest -s this file).
FUZZ_SEED = os.environ.get("MOTHERSHIP_FUZZ_SEED")
REQUEST_TIMEOUT_S = 60.0  # wall time: a loaded 2-core host answers slowly, a hung request must still fail
API = "/api/v1"

# Not fuzzed, and why. (The WebSockets, /api/v1/ws and /cameras/{cam}/ws, are not in the document.)
EXCLUDED: dict[tuple[str, str], str] = {
    ("get", f"{API}/cameras/{{cam}}/stream"): "an MJPEG stream ends only after `max_frames`, which is optional: "
                                             "a case without it never ends (its frames are GET frame.jpg's)",
    ("post", f"{API}/experiments/{{name}}/runs"): "runs a thesis experiment on the lab: minutes of CPU (a name "
                                                  "learned from GET /experiments would start one)",
    ("post", f"{API}/calibration/sim/auto-capture"): "renders up to n_pairs calibration-board pairs: tens of "
                                                      "seconds per case",
    ("post", f"{API}/calibration/camera-robot"): "the camera→robot re-fit drives the robot through its visits: "
                                                 "minutes per case",
    # Looking for the calibration board in a frame without one is OpenCV's exhaustive search: ~10 s per
    # case on this 2-core host (measured: 115 s for POST /captures, 31 s for GET /detect at 6 examples).
    ("post", f"{API}/calibration/captures"): "board detection in a frame with no board: seconds per case",
    ("get", f"{API}/calibration/detect"): "board detection in a frame with no board: seconds per case",
}

# Fields a 422 may name that are the console's state rather than a part of the request: what to do
# first (select, calibrate, capture) — server.services.BadInput's fields and the apply's plan.
STATE_FIELDS = frozenset({"selection", "calibration", "plan", "file", "detection", "captures", "capture",
                          "cameras", "keep", "frame_id", "camera"})
# A message's first field, as server/app.py writes it: `name`, `name.sub`, `name[2]`, `["a key"]` (JSON-quoted).
_QUOTED = r'\["(?:[^"\\]|\\.)*"\]'
FIELD_FIRST = re.compile(rf"^(?P<field>[^\s.\[:]+|{_QUOTED})(?:\.[^\s.\[:]+|\[\d+\]|{_QUOTED})*: \S")
BARE_PHRASES = frozenset(status.phrase.lower() for status in http.HTTPStatus)

# Test-only links (the truth: GET /sim/projections) so the stateful run can reach apply with valid clicks.
TEST_LINKS = (
    Link(("get", f"{API}/sim/projections"), "200", "ClickTheTrueTips", ("post", f"{API}/selection"),
         "the simulated tips' true pixels as the operator's eight clicks (test only)",
         request_body={"frame_id": "$response.body#/frame_id", "left": "$response.body#/left",
                       "right": "$response.body#/right"}),
    Link(("post", f"{API}/reset"), "200", "LookAgain", ("get", f"{API}/sim/projections"),
         "after a reset, the tips' true pixels in the newest pair (test only)"),
)
STATEFUL_OPERATIONS = {("get", f"{API}/sim/projections"), ("post", f"{API}/selection"), ("post", f"{API}/apply"),
                       ("get", f"{API}/jobs/{{job_id}}"), ("post", f"{API}/estop"), ("post", f"{API}/reset")}


# -- the console under test -----------------------------------------------------------------------


@dataclass
class FuzzConsole:
    base_url: str
    tokens: dict[str, str]            # admin, operator
    token_ids: dict[str, int]
    spare_token_ids: list[int]        # what DELETE /auth/tokens/{id} may revoke
    admin_operations: set[tuple[str, str]]
    document: dict[str, Any]
    counts: Counter = field(default_factory=Counter)   # (phase, "METHOD path", status) → answers
    seconds: Counter = field(default_factory=Counter)  # "METHOD path" → wall seconds of its requests (a report)

    def headers(self, method: str, path: str) -> dict[str, str]:
        """`path`: the route's (a template) or a request's, whose query is not part of the route."""
        route = path.partition("?")[0]
        admin = (method.lower(), route) in self.admin_operations or any(
            method.lower() == m and re.fullmatch(re.sub(r"\\{[^}]+\\}", "[^/]+", re.escape(p)), route)
            for m, p in self.admin_operations)
        role = "admin" if admin else "operator"
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def call(self, method: str, path: str, body: Any = None) -> requests.Response:
        return requests.request(method, self.base_url + path, json=body, timeout=REQUEST_TIMEOUT_S,
                                headers=self.headers(method, path))


def _admin_operations(data_dir: Path) -> set[tuple[str, str]]:
    """(method, path) of every route whose dependencies require the admin role (server/auth.py)."""
    from fastapi.routing import APIRoute

    from server.app import create_app
    from server.settings import Settings

    app = create_app(Settings(data_dir=data_dir))  # no lifespan: nothing starts
    try:
        from fastapi.routing import iter_route_contexts  # FastAPI ≥ 0.16x keeps included routers nested
        routes = [(context.path, context.original_route) for context in iter_route_contexts(app.routes)]
    except ImportError:
        routes = [(getattr(route, "path", ""), route) for route in app.routes]

    def needs_admin(dependant: Any) -> bool:
        return any(getattr(d.call, "__name__", "") == "require_admin" or needs_admin(d) for d in dependant.dependencies)

    return {(method.lower(), path) for path, route in routes if isinstance(route, APIRoute)
            and needs_admin(route.dependant) for method in route.methods}


@pytest.fixture(scope="module", autouse=True)
def _fast_hypothesis_printer():
    """schemathesis' printer for this module's tests only (tests/hypothesis_printer.py says why)."""
    with schemathesis_printer():
        yield


@pytest.fixture(scope="module")
def fuzz_console(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("fuzz")
    admin_operations = _admin_operations(tmp_path_factory.mktemp("routes"))
    assert (("get", f"{API}/audit") in admin_operations and ("post", f"{API}/selection") not in admin_operations), \
        "the walk of the routes' dependencies did not find the admin routes"
    console = None
    with real_console(data_dir, camera_min_period_s=0.5, state_hz=5.0) as base_url:
        admin = (data_dir / "admin-token").read_text().strip()
        made: dict[str, tuple[str, int]] = {}
        for name, role in (("fuzz-operator", "operator"), ("spare-1", "viewer"), ("spare-2", "operator"),
                           ("spare-3", "admin")):
            answer = requests.post(f"{base_url}{API}/auth/tokens", json={"role": role, "name": name},
                                   headers={"Authorization": f"Bearer {admin}"}, timeout=REQUEST_TIMEOUT_S)
            assert answer.status_code == 201, answer.text
            made[name] = (answer.json()["token"], answer.json()["id"])
        me = requests.get(f"{base_url}{API}/auth/me", headers={"Authorization": f"Bearer {admin}"},
                          timeout=REQUEST_TIMEOUT_S)
        tokens = {"admin": admin, "operator": made["fuzz-operator"][0]}
        admin_id = next(t["id"] for t in requests.get(f"{base_url}{API}/auth/tokens", timeout=REQUEST_TIMEOUT_S,
                                                      headers={"Authorization": f"Bearer {admin}"}).json()["tokens"]
                        if t["name"] == me.json()["name"] and t["role"] == "admin")
        document = requests.get(f"{base_url}/openapi.json", timeout=REQUEST_TIMEOUT_S).json()
        assert document == COLLECTED_DOCUMENT, "the served /openapi.json differs from the collected one"
        console = FuzzConsole(base_url, tokens, {"admin": admin_id, "operator": made["fuzz-operator"][1]},
                              [made[name][1] for name in ("spare-1", "spare-2", "spare-3")], admin_operations, document)

        def ready() -> bool:  # asking for a frame wakes the idle cameras (server/camera_hub.py)
            frame = console.call("GET", f"{API}/cameras/left/frame.jpg")
            return frame.status_code == 200 and console.call("GET", f"{API}/state").json()["bringup"].get("state") == "done"

        wait_for(ready, 180, "the console's bring-up (homing) and its first frame pair", poll_s=0.2)
        yield console
    if console is not None and console.counts:
        _print_counts(console)


def _print_counts(console: FuzzConsole) -> None:
    """The fuzzing figures (`pytest -s` shows them): answers per phase and status, operations covered."""
    counts = console.counts
    documented = sum(len(operations) for operations in console.document["paths"].values())
    print(f"\nfuzz: {documented} operations in /openapi.json, {len(EXCLUDED)} excluded")
    for phase in sorted({key[0] for key in counts}):
        answers = {key: n for key, n in counts.items() if key[0] == phase}
        operations = {key[1] for key in answers}
        statuses = Counter()
        for (_, _, status), n in answers.items():
            statuses[status] += n
        print(f"\nfuzz {phase}: {sum(answers.values())} requests over {len(operations)} operations; "
              f"by status: {dict(sorted(statuses.items()))}")
    slowest = ", ".join(f"{label} {s:.1f} s" for label, s in console.seconds.most_common(6))
    print(f"fuzz: the operations' answers took {sum(console.seconds.values()):.1f} s; slowest: {slowest}")


# -- the checks -----------------------------------------------------------------------------------


def _request_names(case: Any) -> set[str]:
    """The names a 422 may put first for this case: its parameters, its body's fields, `body` itself."""
    names = {"body"}
    for container in (case.path_parameters, case.query, case.headers, case.cookies):
        names.update(str(k) for k in (container or {}))
    for parameter in case.operation.iter_parameters():
        names.add(str(parameter.name))
    if isinstance(case.body, dict):
        names.update(str(k) for k in case.body)
    body_schema = _body_schema(case)
    names.update(str(k) for k in (body_schema.get("properties") or {}))
    return names


def _body_schema(case: Any) -> dict[str, Any]:
    """The JSON body's schema (its refs resolved against the document), {} if none."""
    document = case.operation.schema.raw_schema
    operation = document["paths"][case.operation.path][case.operation.method.lower()]
    schema = operation.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})
    candidates = [schema, *schema.get("anyOf", [])]
    for candidate in candidates:
        ref = candidate.get("$ref")
        if ref:
            resolved = document
            for part in ref.removeprefix("#/").split("/"):
                resolved = resolved[part]
            return resolved
    return schema


def errors_name_the_field(ctx: Any, response: Any, case: Any) -> bool | None:
    """A 4xx is the console's ErrorBody; a 422 names the field at fault first; others say what to do."""
    status = response.status_code
    if not 400 <= status < 500:
        return None
    try:
        body = response.json()
    except ValueError:
        raise AssertionError(f"{status}: not the console's JSON error body (server.schemas.ErrorBody): "
                             f"{response.text[:200]!r}") from None
    message = body.get("message") if isinstance(body, dict) else None
    if not isinstance(message, str) or not message.strip() or "detail" not in body:
        raise AssertionError(f"{status}: the error body lacks `message` or `detail` (server.schemas.ErrorBody): "
                             f"{str(body)[:200]}")
    if status == 422:
        named = FIELD_FIRST.match(message)
        if named is None:
            raise AssertionError(f"422 whose message does not start with the field at fault: {message[:200]!r}")
        root = json.loads(named["field"][1:-1]) if named["field"].startswith('["') else named["field"]
        allowed = _request_names(case) | STATE_FIELDS
        if root not in allowed:
            raise AssertionError(f"422 naming {root!r}, which is neither a part of this request "
                                 f"({sorted(_request_names(case))}) nor a known console state: {message[:200]!r}")
        if isinstance(body["detail"], list):
            for item in body["detail"]:
                if not (isinstance(item, dict) and item.get("loc") and item.get("msg")):
                    raise AssertionError(f"422 detail item without a loc or msg: {item!r}")
        return None
    words = message.split()
    if message.strip().lower() in BARE_PHRASES or len(words) < 4:
        raise AssertionError(f"{status} that does not say what is wrong or what to do: {message!r}")
    return None


SCHEMATHESIS_CONFIG = {
    "generation": {"mode": "all", "max-examples": FUZZ_EXAMPLES, "database": "none"},
    **({} if FUZZ_SEED is None else {"seed": int(FUZZ_SEED)}),
    "request-retries": 0,  # no retries: a request that fails once is a finding
    "request-timeout": REQUEST_TIMEOUT_S,
    # The coverage phase's unexpected-method probes: one per operation is enough to see the 405's message
    # (the same handler answers every method), eight would be a third of all requests.
    "phases": {"coverage": {"unexpected-methods": ["TRACE"]},
               "stateful": {"max-steps": STATEFUL_STEPS, "inference": {"algorithms": []}}},
    # The checks that apply here (the rest need what the console does not have: security schemes,
    # several users' objects) and errors_name_the_field, added to each call.
    "checks": {"enabled": False, "not_a_server_error": {"enabled": True}, "status_code_conformance": {"enabled": True},
               "response_schema_conformance": {"enabled": True}, "content_type_conformance": {"enabled": True},
               "negative_data_rejection": {"enabled": True}, "ensure_resource_availability": {"enabled": True},
               "use_after_free": {"enabled": True}},
}


def _schema(console: FuzzConsole, document: dict[str, Any]):
    schema = schemathesis.openapi.from_dict(document, config=schemathesis.Config.from_dict(SCHEMATHESIS_CONFIG))
    schema.config.update(base_url=console.base_url)
    return schema


def _protect_tokens(console: FuzzConsole, case: Any) -> None:
    """DELETE /auth/tokens/{id} revokes a spare token, never the two this test signs in with."""
    if case.operation.path != f"{API}/auth/tokens/{{token_id}}" or not case.path_parameters:
        return
    try:  # as the server reads the path: "3", "03", "+3" and "3.0" are all token 3
        token_id = float(str(case.path_parameters.get("token_id")).strip())
    except ValueError:
        return
    if token_id in console.token_ids.values():
        case.path_parameters["token_id"] = console.spare_token_ids[int(token_id) % len(console.spare_token_ids)]


# -- the links, walked once by hand ---------------------------------------------------------------


def _resolve(expression: str, answer: dict[str, Any]) -> Any:
    """A link's `$response.body#/pointer` against an answer's JSON (what a client following it does)."""
    assert expression.startswith("$response.body#/"), expression
    value: Any = answer
    for part in expression.removeprefix("$response.body#/").split("/"):
        value = value[int(part)] if isinstance(value, list) else value[part]
    return value


def _link(document: dict[str, Any], method: str, path: str, status: str, name: str) -> dict[str, Any]:
    return document["paths"][path][method]["responses"][status]["links"][name]


def _target(document: dict[str, Any], operation_id: str) -> tuple[str, str]:
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            if operation.get("operationId") == operation_id:
                return method, path
    raise AssertionError(f"no operation {operation_id!r} in the document")


def _settle(console: FuzzConsole) -> None:
    """No job running or bring-up homing, the E-stop not latched, the camera→robot transform not marked
    stale (a fuzzed activate does that), the cups on their stand: what a fresh workflow starts from."""
    def idle() -> dict | None:
        state = console.call("GET", f"{API}/state").json()
        busy = (state.get("executor") or {}).get("busy") or state["bringup"].get("state") == "running"
        return None if busy else state

    state = wait_for(idle, 120, "the console's executor and bring-up to be idle", poll_s=0.2)
    if state["estop"]["latched"]:
        answer = console.call("POST", f"{API}/reset")
        assert answer.status_code == 200, answer.text
    if (state.get("calibration") or {}).get("stale"):
        answer = console.call("POST", f"{API}/calibration/camera-robot/keep")
        assert answer.status_code == 200, answer.text
    answer = console.call("POST", f"{API}/sim/cups/reset")
    assert answer.status_code == 200, answer.text


def test_the_documents_links_walk_selection_apply_job_estop_reset(fuzz_console):
    """Following the document's links by hand from a valid selection: apply, its job, E-stop, reset."""
    console, document = fuzz_console, fuzz_console.document
    _settle(console)
    truth = console.call("GET", f"{API}/sim/projections").json()
    selected = console.call("POST", f"{API}/selection", {k: truth[k] for k in ("frame_id", "left", "right")})
    assert selected.status_code == 200, selected.text
    assert selected.json()["usable"], selected.json()["placement"]

    link = _link(document, "post", f"{API}/selection", "200", "ApplyThisSelection")
    method, path = _target(document, link["operationId"])
    applied = console.call(method, path, {k: _resolve(v, selected.json()) for k, v in link["requestBody"].items()})
    assert (method, path, applied.status_code) == ("post", f"{API}/apply", 202), applied.text

    link = _link(document, "post", f"{API}/apply", "202", "TheJob")
    method, path = _target(document, link["operationId"])
    job_path = path.format(**{k: _resolve(v, applied.json()) for k, v in link["parameters"].items()})
    job = console.call(method, job_path)
    assert job.status_code == 200 and job.json()["job_id"] == applied.json()["job_id"], job.text

    method, path = _target(document, _link(document, "post", f"{API}/apply", "202", "StopTheJob")["operationId"])
    stopped = console.call(method, path)
    assert (path, stopped.status_code, stopped.json()["latched"]) == (f"{API}/estop", 200, True), stopped.text

    method, path = _target(document, _link(document, "post", f"{API}/estop", "200", "Reset")["operationId"])
    wait_for(lambda: not (console.call("GET", f"{API}/state").json().get("executor") or {}).get("busy"), 120,
             "the stopped job to end")
    reset = console.call(method, path)
    assert (path, reset.status_code) == (f"{API}/reset", 200), reset.text
    wait_for(lambda: not console.call("GET", f"{API}/state").json()["estop"]["latched"], 30,
             "the state snapshot (the monitor's, at state_hz) to show the latch cleared")


# -- what the fuzzer found, one example each (the fix is named in each test) --------------------


def _raw(console: FuzzConsole, method: str, path: str, data: bytes | None = None) -> requests.Response:
    headers = {**console.headers(method, path), "Content-Type": "application/json"}
    return requests.request(method, console.base_url + path, data=data, headers=headers, timeout=REQUEST_TIMEOUT_S)


def test_found_a_method_a_route_does_not_take_was_a_bare_405(fuzz_console):
    """TRACE /api/v1/health gave {"detail": "Method Not Allowed"} (no message; Starlette's handler, not
    the console's). Fix: server/app.py handles Starlette's HTTPException, server/error_messages.py words it."""
    answer = _raw(fuzz_console, "TRACE", f"{API}/health")
    assert answer.status_code == 405
    assert answer.json()["message"] == f"method: TRACE is not allowed on {API}/health; /docs lists each route's methods"
    unknown = _raw(fuzz_console, "GET", f"{API}/no-such-route")
    assert unknown.status_code == 404 and unknown.json()["message"].startswith(f"path: no API route {API}/no-such-route")


def test_found_a_body_that_is_not_utf8_was_a_bare_400(fuzz_console):
    """POST /auth/tokens with bytes that are not UTF-8 gave 400 {"detail": "There was an error parsing the body"}."""
    answer = _raw(fuzz_console, "POST", f"{API}/auth/tokens", b"7#x\xe5e\xff\xfe")
    assert answer.status_code == 400
    assert answer.json()["message"].startswith("body: could not be read as JSON (it must be UTF-8 text)")


def test_found_broken_json_named_a_character_position_as_the_field(fuzz_console):
    """POST /auth/signin with `,\t` gave 422 "[0]: JSON decode error" (loc ["body", 0] is a position)."""
    answer = _raw(fuzz_console, "POST", f"{API}/auth/signin", b",\t")
    assert answer.status_code == 422
    assert answer.json()["message"] == "body: not valid JSON at character 0 (JSON decode error); send a JSON object"


def test_found_an_unnamed_extra_field_was_reported_as_the_whole_body(fuzz_console):
    """An extra field with an empty key gave "body: Extra inputs are not permitted"; it is quoted now."""
    answer = fuzz_console.call("POST", f"{API}/teats/auto_apply", {"enabled": False, "": 1, "a b": 2})
    assert answer.status_code == 422
    assert answer.json()["message"] == '[""]: Extra inputs are not permitted; ["a b"]: Extra inputs are not permitted'


@pytest.mark.parametrize("path,body,field_name", [
    (f"{API}/teats/auto_apply", {"enabled": 0}, "enabled"),                          # was 200: auto-apply off
    (f"{API}/cameras/freeze", {"frozen": False, "frame_id": False}, "frame_id"),     # was 200
    (f"{API}/apply", {"wait_for_selection": 0}, "wait_for_selection"),               # was 202: a job started
    (f"{API}/sim/cow/movement", {"displacement_mm": [False, 0, 0]}, "displacement_mm[0]"),  # was 200: she moved
    (f"{API}/sim/cow", {"seed": 1.0}, "seed"),                                     # was 200: a new cow
])
def test_found_a_value_of_another_json_type_was_coerced(fuzz_console, path, body, field_name):
    """Lax validation turned 0 into False, false into 0 and 1.0 into 1. Fix: server/schemas.py's Body is strict."""
    answer = fuzz_console.call("POST", path, body)
    assert answer.status_code == 422, answer.text
    assert answer.json()["message"].startswith(f"{field_name}: "), answer.json()["message"]


def test_strict_bodies_still_take_json_arrays_for_pairs_and_integers_for_numbers():
    """What strictness must not refuse: a JSON array for a (u, v) pair, an integer where a number is asked."""
    from pydantic import ValidationError

    from server.schemas import CowMovementBody, RefitBody

    assert RefitBody.model_validate({"click": {"left": [1, 2.5], "right": [3, 4]}}).click.left == (1.0, 2.5)
    assert CowMovementBody.model_validate({"displacement_mm": [1, 0, 0], "duration_s": 1}).duration_s == 1.0
    with pytest.raises(ValidationError, match="click.left"):
        RefitBody.model_validate({"click": {"left": [True, 2], "right": [3, 4]}})


@pytest.mark.parametrize("method,path,field_name", [
    ("GET", f"{API}/audit?offset=838111475690470899712", "offset"),   # was 500: OverflowError from SQLite
    ("DELETE", f"{API}/auth/tokens/{2**64}", "token_id"),            # the same class: ids the database looks up
    ("GET", f"{API}/sessions/{2**64}/export.csv", "session_id"),
])
def test_found_an_integer_beyond_sqlite_was_a_500(fuzz_console, method, path, field_name):
    """Fix: the ids and offsets that reach SQLite are bounded (server.schemas.SQLITE_INTEGER_MAX): a 422."""
    answer = fuzz_console.call(method, path)
    assert answer.status_code == 422, answer.text
    assert answer.json()["message"].startswith(f"{field_name}: "), answer.json()["message"]


def test_found_compare_named_a_field_the_request_does_not_have(fuzz_console):
    """GET /calibration/compare?a= gave 422 "name: letters, digits…" (the service's own argument). Fix:
    server/calibration_service.py names the query parameter, a or b."""
    answer = fuzz_console.call("GET", f"{API}/calibration/compare?a=")
    assert answer.status_code == 422 and answer.json()["message"].startswith("a: letters, digits"), answer.text
    missing = fuzz_console.call("GET", f"{API}/calibration/compare?a=no-such-calibration")
    assert missing.status_code == 404 and missing.json()["message"].startswith("a: no calibration"), missing.text


def test_found_a_422_with_text_detail_broke_the_documented_422(fuzz_console):
    """POST /calibration/import with no file gave 422 {"detail": "file: the upload is empty"}, which FastAPI's
    documented 422 (HTTPValidationError: detail a list) does not allow. Fix: server/openapi_document.py
    documents the console's error bodies: a 422 is UnprocessableBody (message; detail a list or the text)."""
    answer = fuzz_console.call("POST", f"{API}/calibration/import?name=fuzz&filename=fuzz.yaml")
    assert answer.status_code == 422 and answer.json()["detail"] == "file: the upload is empty", answer.text
    document = fuzz_console.document
    documented = document["paths"][f"{API}/calibration/import"]["post"]["responses"]
    assert documented["422"]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/UnprocessableBody"}
    assert {"type": "string"} in document["components"]["schemas"]["UnprocessableBody"]["properties"]["detail"]["anyOf"]
    assert documented["4XX"]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorBody"}


# -- every operation, fuzzed ----------------------------------------------------------------------


def _collected_document() -> dict[str, Any]:
    """The document as the app builds it (no lifespan: nothing starts), for pytest to collect one test per
    operation. The served document is checked to be the same (`fuzz_console`)."""
    from server.app import create_app
    from server.settings import Settings

    return create_app(Settings(data_dir=Path("unused-data-dir"))).openapi()


COLLECTED_DOCUMENT = _collected_document()
FUZZED_DOCUMENT = copy.deepcopy(COLLECTED_DOCUMENT)
FUZZED_DOCUMENT["paths"] = {path: {method: op for method, op in operations.items() if (method, path) not in EXCLUDED}
                            for path, operations in FUZZED_DOCUMENT["paths"].items()}
fuzzed_schema = schemathesis.openapi.from_dict(FUZZED_DOCUMENT,
                                               config=schemathesis.Config.from_dict(SCHEMATHESIS_CONFIG))
OPERATIONS = [result.ok().label for result in fuzzed_schema.get_all_operations()]

# No shrinking: on a real server it multiplies a failing operation's requests by ten or more; the
# report's curl line reproduces the failing request as it was (MOTHERSHIP_FUZZ_SHRINK=1 shrinks).
PHASES = [Phase.explicit, Phase.generate, *([Phase.shrink] if os.environ.get("MOTHERSHIP_FUZZ_SHRINK") else [])]


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=FUZZ_SEED is None, database=None, phases=PHASES,
          suppress_health_check=list(HealthCheck))
def _fuzz_one_case(case, fuzz_console):
    _protect_tokens(fuzz_console, case)
    headers = fuzz_console.headers(case.method, case.path)
    response = case.call(base_url=fuzz_console.base_url, headers=headers, timeout=REQUEST_TIMEOUT_S)
    fuzz_console.seconds[case.operation.label] += response.elapsed  # seconds (a report)
    fuzz_console.counts[("operations", case.operation.label, response.status_code)] += 1
    case.validate_response(response, additional_checks=[errors_name_the_field], headers=headers)


@pytest.fixture(scope="module")
def operation_tests() -> dict[str, Any]:
    """One Hypothesis test per operation, as schemathesis builds them (its examples, coverage and fuzzing
    phases). Not schemathesis' own collection (`schema.parametrize()`): under pytest 9 its items all get
    the same node id, so pytest-xdist (`make test`) ran one of them; here pytest names each operation."""
    from schemathesis.pytest.lazy import get_all_tests

    tests = {}
    for result in get_all_tests(schema=fuzzed_schema, test_func=_fuzz_one_case,
                                settings=_fuzz_one_case._hypothesis_internal_use_settings, given_kwargs={}):
        operation, test = result.ok()  # an operation schemathesis cannot build fails here, naming it
        tests[operation.label] = test
    assert sorted(tests) == sorted(OPERATIONS)
    return tests


@pytest.mark.parametrize("operation", OPERATIONS)
def test_every_operation_answers_without_5xx_and_names_the_field(operation, fuzz_console, operation_tests):
    from schemathesis.core.failures import FailureGroup, as_reported_failure

    try:
        operation_tests[operation](fuzz_console=fuzz_console)
    except FailureGroup as failures:  # schemathesis' report: each failure, its response and a curl line
        raise as_reported_failure(failures) from None


# -- stateful: the workflow from the links ------------------------------------------------------


def test_stateful_workflow_from_the_links(fuzz_console):
    """Selection → apply → the job → E-stop → reset, drawn by schemathesis' state machine from the links."""
    console = fuzz_console
    _settle(console)
    document = copy.deepcopy(console.document)
    document["paths"] = {path: {method: op for method, op in operations.items() if (method, path) in STATEFUL_OPERATIONS}
                         for path, operations in document["paths"].items()
                         if any((method, path) in STATEFUL_OPERATIONS for method in operations)}
    link_operations(document, TEST_LINKS)
    schema = _schema(console, document)
    transitions: Counter = Counter()

    class Workflow(schema.as_state_machine()):
        def get_call_kwargs(self, case):
            return {"headers": console.headers(case.method, case.path), "timeout": REQUEST_TIMEOUT_S}

        def step(self, input):
            if input.transition is not None:
                transitions[input.transition.id] += 1
            return super().step(input)

        def after_call(self, response, case):
            super().after_call(response, case)
            console.counts[("stateful", case.operation.label, response.status_code)] += 1

        def validate_response(self, response, case, additional_checks=None, **kwargs):
            super().validate_response(response, case, additional_checks=[errors_name_the_field], **kwargs)

    started = time.monotonic()  # wall time: a report
    run_state_machine_as_test(Workflow, settings=settings(
        max_examples=STATEFUL_SCENARIOS, stateful_step_count=STATEFUL_STEPS, deadline=None, database=None,
        phases=PHASES,
        suppress_health_check=list(HealthCheck)))
    print(f"\nfuzz stateful: links followed {dict(transitions)} in {time.monotonic() - started:.1f} s")
    assert transitions, "the state machine followed no link: are the document's links there?"
