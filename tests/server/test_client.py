"""The Python client (server/client.py) against the real console under uvicorn on 127.0.0.1: the
automation test of docs/client.md, run exactly as it is written there, and typed refusals that
name the field (issue 18, "One definition of every message")."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
import pytest
from pydantic import ValidationError

from server.client import ApiError, MothershipClient
from server.schemas import SelectionAnswer
from tests.real_console import real_console

DOC = Path(__file__).resolve().parents[2] / "docs" / "client.md"


def documented_example() -> tuple[str, str]:
    """(source, test function name) of the first Python block under "## An automation test"."""
    text = DOC.read_text()
    section = text[text.index("## An automation test"):]
    source = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    name = re.search(r"^def (test_\w+)\(", source, re.M).group(1)
    return source, name


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(base URL, an operator's token) of a real console serving on a free loopback port."""
    data_dir = tmp_path_factory.mktemp("client-console")
    with real_console(data_dir, viser_port=None) as base_url:
        admin = (data_dir / "admin-token").read_text().strip()
        made = httpx.post(f"{base_url}/api/v1/auth/tokens", json={"role": "operator", "name": "client-test"},
                          headers={"Authorization": f"Bearer {admin}"}, timeout=10)
        assert made.status_code == 201, made.text
        yield base_url, made.json()["token"]


def test_refusals_are_typed_and_name_the_field(served):
    base_url, token = served
    with MothershipClient(base_url, token) as client:
        assert client.sign_in().role == "operator"
        assert client.health().mode == "sim"
        pixels = [[600.0, 400.0]] * 4
        with pytest.raises(ApiError) as refused:
            client.select(10**9, pixels, pixels)
        assert refused.value.status_code == 422 and refused.value.message.startswith("frame_id: "), refused.value
        with pytest.raises(ValidationError, match="left"):  # checked by the server's own model: nothing is sent
            client.select(0, pixels[:3], pixels)
        with pytest.raises(ApiError) as unknown:
            client.wait_for_job("nosuchjob", timeout_s=5)
        assert unknown.value.status_code == 404 and unknown.value.message.startswith("job_id: ")
        assert isinstance(client.teats().teats, list)
    with MothershipClient(base_url, "ms_not-a-token") as stranger, pytest.raises(ApiError) as refused:
        stranger.sign_in()
    assert refused.value.status_code == 401


@pytest.mark.slow
def test_the_documented_automation_test_passes(served):
    source, name = documented_example()
    namespace: dict = {}
    exec(compile(source, str(DOC), "exec"), namespace)  # noqa: S102 - our own documentation's example
    namespace[name](*served)
    with MothershipClient(*served) as client:  # what it left behind is typed too
        latest = client.teats()
        assert isinstance(latest, SelectionAnswer) and [t.source for t in latest.teats] == ["stereo"] * 4
        assert client.jobs()[-1].state == "done"
        assert any(event.type == "selection" for event in client.events(limit=50))
