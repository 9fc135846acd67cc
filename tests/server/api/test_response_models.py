"""Every API route declares the pydantic model of its answer, so the OpenAPI document is complete
(issue 18, "One definition of every message"); the models change no answer (server/schemas.py)."""

from __future__ import annotations

import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute
from pydantic import BaseModel

from server.app import API_PREFIX, create_app
from server.schemas import LatestSelection, Message, SelectionAnswer
from server.settings import Settings

# Routes that answer bytes, not a JSON message: camera frames and the MJPEG stream, the session's CSV
# export, calibration thumbnails, plots and file exports, experiment report files. (The WebSockets,
# /cameras/{cam}/ws and /ws, are APIWebSocketRoutes: their messages are server/schemas.py's too.)
NOT_JSON = {
    ("GET", "/api/v1/cameras/{cam}/frame.jpg"),
    ("GET", "/api/v1/cameras/{cam}/frame.png"),
    ("GET", "/api/v1/cameras/{cam}/stream"),
    ("GET", "/api/v1/sessions/{session_id}/export.csv"),
    ("GET", "/api/v1/calibration/captures/{capture_id}/thumb.jpg"),
    ("GET", "/api/v1/calibration/runs/{run_id}/plots/{figure}.png"),
    ("GET", "/api/v1/calibration/saved/{name}/export.yaml"),
    ("GET", "/api/v1/calibration/saved/{name}/export.mat"),
    ("GET", "/api/v1/experiments/{name}/runs/{run_id}/files/{file_name}"),
}
WEBSOCKETS = {"/api/v1/cameras/{cam}/ws", "/api/v1/ws"}


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    return create_app(Settings(data_dir=tmp_path_factory.mktemp("schemas")))  # no lifespan: nothing starts


def api_routes(app) -> list[tuple[str, object]]:
    """(full path, route) of every route under the API prefix, routers' prefixes included."""
    try:
        from fastapi.routing import iter_route_contexts  # FastAPI ≥ 0.16x keeps included routers nested
    except ImportError:
        return [(route.path, route) for route in app.routes if getattr(route, "path", "").startswith(API_PREFIX)]
    return [(context.path, context.original_route) for context in iter_route_contexts(app.routes)
            if (context.path or "").startswith(API_PREFIX)]


def test_every_api_route_declares_a_response_model(app):
    routes = api_routes(app)
    assert len(routes) > 50, "the walk found too few routes: has FastAPI's routing changed?"
    missing, seen_websockets, seen_files = [], set(), set()
    for path, route in routes:
        if isinstance(route, APIWebSocketRoute):
            seen_websockets.add(path)
            continue
        assert isinstance(route, APIRoute), (path, route)
        for method in sorted(route.methods):
            if (method, path) in NOT_JSON:
                seen_files.add((method, path))
                continue
            model = route.response_model
            if not (isinstance(model, type) and issubclass(model, BaseModel)):
                missing.append(f"{method} {path}: {model!r}")
    assert not missing, "routes without a pydantic response_model:\n" + "\n".join(missing)
    assert seen_websockets == WEBSOCKETS
    assert seen_files == NOT_JSON, NOT_JSON - seen_files  # the allow-list names only routes that exist


def test_the_openapi_document_gives_every_json_answer_a_schema(app):
    document = app.openapi()
    empty = []
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            for code, answer in operation["responses"].items():
                schema = answer.get("content", {}).get("application/json", {}).get("schema")
                if code.startswith("2") and "application/json" in answer.get("content", {}) and not schema:
                    empty.append(f"{method.upper()} {path} {code}")
    assert not empty, empty
    teat = document["components"]["schemas"]["TeatAnswer"]["properties"]
    assert {"robot_mm", "measured_robot_mm", "source"} <= set(teat)


def test_a_message_serialises_what_it_was_given_and_nothing_more():
    answer = LatestSelection.model_validate({"selection_id": None, "frame_id": None, "teats": [], "cow": "B-1",
                                             "misidentification": None, "placement": None, "later_field": [1, 2]})
    assert answer.model_dump(mode="json") == {"selection_id": None, "frame_id": None, "teats": [], "cow": "B-1",
                                              "misidentification": None, "placement": None, "later_field": [1, 2]}
    assert issubclass(SelectionAnswer, Message)


def test_a_wrongly_typed_answer_names_the_field():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"teats\.0\.source"):
        SelectionAnswer.model_validate({"teats": [{"id": 1, "camera_mm": [0, 0, 0], "robot_mm": [0, 0, 0],
                                                   "sigma_mm": [1, 1, 1], "residual_px": [None, None],
                                                   "source": "guessed"}]})
