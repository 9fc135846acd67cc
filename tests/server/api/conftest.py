"""One console app per test module: a real simulated lab (drivers on ptys to the twins, rendered
cameras), a real SQLite file in a tmp data dir, FastAPI's TestClient running the lifespan."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings


@dataclass
class Console:
    client: TestClient
    services: object
    data_dir: Path
    tokens: dict[str, str]

    def headers(self, role: str | None) -> dict[str, str]:
        return {} if role is None else {"Authorization": f"Bearer {self.tokens[role]}"}

    def frame_id(self) -> int:
        return self.services.hub.latest().frame_id


def start_console(tmp_path_factory, **overrides) -> tuple[Console, TestClient]:
    data_dir = tmp_path_factory.mktemp("console")
    settings = Settings(data_dir=data_dir, camera_min_period_s=overrides.pop("camera_min_period_s", 0.5),
                        state_hz=overrides.pop("state_hz", 5.0),
                        viser_port=overrides.pop("viser_port", None), **overrides)
    app = create_app(settings)
    client = TestClient(app)
    client.__enter__()
    services = app.state.services
    admin = (data_dir / "admin-token").read_text().strip()
    tokens = {"admin": admin}
    for role in ("viewer", "operator"):
        tokens[role], _ = services.tokens.create(role, f"test-{role}")
    assert services.hub.wait_for_frame(120) is not None, "the simulated cameras gave no frame in 120 s"
    deadline = time.monotonic() + 120
    while services.bringup.get("state") == "running" and time.monotonic() < deadline:
        time.sleep(0.1)  # homing: reset and apply are refused meanwhile
    assert services.bringup.get("state") == "done", services.bringup
    return Console(client, services, data_dir, tokens), client


@pytest.fixture(scope="module")
def console(request, tmp_path_factory):
    """The module's console; a module sets `CONSOLE_SETTINGS = {...}` (start_console's overrides, e.g.
    camera_min_period_s or viser_port) to start it otherwise."""
    console, client = start_console(tmp_path_factory, **getattr(request.module, "CONSOLE_SETTINGS", {}))
    try:
        yield console
    finally:
        client.__exit__(None, None, None)


def call(console, method: str, path: str, role: str | None = "operator", body=None):
    """One request to the console as `role` (None: no token), `body` sent as JSON."""
    return console.client.request(method, path, headers=console.headers(role), json=body)


def wait_run(console, path: str, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        body = console.client.get(path, headers=console.headers("viewer")).json()
        if body["status"] != "running":
            return body
        time.sleep(0.2)
    raise AssertionError(f"{path} still running after {timeout_s} s")
