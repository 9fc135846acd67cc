"""web/types.js is what `mothership web-types` writes from server/schemas.py now, and the web client
names only shapes it defines (issue 18, "One definition of every message").

A schema change without regenerating fails here: run `mothership web-types` and commit web/types.js.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from fastapi.routing import APIRoute
from pydantic import BaseModel

from drivers.config_files import web_dir
from server.cli import main
from server.commands.jsdoc_types import generate, js_type
from server.schemas import FINAL_JOB_STATES, WS_MESSAGES

TYPES_JS = web_dir() / "types.js"
PAGES = ("operator.js", "common.js", "dashboard.js", "recovery.js")
TYPEDEF = re.compile(r"@typedef \{.*\} (\w+)\n")


@pytest.fixture(scope="module")
def generated() -> str:
    return generate()


def typedef_names(text: str) -> set[str]:
    return set(TYPEDEF.findall(text))


def test_web_types_js_is_what_the_generator_writes_now(generated):
    assert TYPES_JS.exists(), f"{TYPES_JS} is missing: run `mothership web-types`"
    assert TYPES_JS.read_text() == generated, (
        f"{TYPES_JS} is not what server/schemas.py gives now: run `mothership web-types` and commit it")


def test_the_command_writes_the_file_and_check_tells_stale_from_fresh(tmp_path, generated, capsys):
    out = tmp_path / "types.js"
    assert main(["web-types", "--check", "--out", str(out)]) == 1  # missing
    assert main(["web-types", "--out", str(out)]) == 0
    assert out.read_text() == generated
    assert main(["web-types", "--check", "--out", str(out)]) == 0
    out.write_text(generated.replace("@typedef {Object} Job\n", "@typedef {Object} OldJob\n"))
    assert main(["web-types", "--check", "--out", str(out)]) == 1
    assert "out of date: run `mothership web-types`" in capsys.readouterr().err
    assert main(["web-types", "--out", str(tmp_path / "no-such-dir" / "types.js")]) == 2
    assert "no directory" in capsys.readouterr().err


def test_every_ws_message_and_every_route_answer_has_a_typedef(generated, tmp_path):
    from server.app import create_app  # noqa: PLC0415
    from server.settings import Settings  # noqa: PLC0415
    from tests.server.api.test_response_models import api_routes  # noqa: PLC0415 - the walk of the routes

    names = typedef_names(generated)
    assert {model.__name__ for model in WS_MESSAGES.values()} <= names
    assert {"AnyWsMessage", "ExecutorEvent", "FinalJobState"} <= names
    answers = set()
    for _, route in api_routes(create_app(Settings(data_dir=tmp_path))):  # no lifespan: nothing starts
        model = getattr(route, "response_model", None) if isinstance(route, APIRoute) else None
        if isinstance(model, type) and issubclass(model, BaseModel):
            answers.add(model.__name__)
    assert len(answers) > 40, "the walk found too few answers: has FastAPI's routing changed?"
    assert answers <= names, f"answers without a typedef: {sorted(answers - names)}"


def test_a_typedef_carries_the_schema_fields_types_and_optionality(generated):
    block = generated[generated.index("@typedef {Object} TeatAnswer"):]
    block = block[:block.index("*/")]
    assert "@property {number} id\n" in block
    assert "@property {Array<number>} robot_mm - the final estimate" in block
    assert "@property {(Array<number>|null)} [measured_robot_mm]" in block  # absent unless triangulated
    assert '@property {("stereo"|"pattern"|"repaired")} source' in block
    job_message = generated[generated.index("@typedef {Object} JobMessage"):]
    job_message = job_message[:job_message.index("*/")]
    assert '@property {"job"} type\n' in job_message  # always sent (WsMessage.always_sent), so not [optional]
    assert "JobStarted|" in job_message and "|OtherExecutorEvent)} data" in job_message
    final = "|".join(f'"{s}"' for s in FINAL_JOB_STATES)
    assert f"@typedef {{({final})}} FinalJobState" in generated


@pytest.mark.parametrize(("schema", "expected"), [
    ({"type": "integer"}, "number"),
    ({"anyOf": [{"type": "string"}, {"type": "null"}]}, "(string|null)"),
    ({"type": "array", "prefixItems": [{"type": "number"}, {"type": "number"}]}, "[number, number]"),
    ({"type": "object", "additionalProperties": {"$ref": "#/$defs/SidePixels"}}, "Object<string, SidePixels>"),
    ({"type": "object"}, "Object<string, *>"),
    ({"enum": ["a", "b"]}, '("a"|"b")'),
    ({}, "*"),
])
def test_json_schema_types_map_to_jsdoc(schema, expected):
    assert js_type(schema) == expected


def test_the_pages_name_only_typedefs_types_js_has(generated):
    names = typedef_names(generated)
    used: dict[str, set[str]] = {}
    for page in PAGES:
        text = (web_dir() / page).read_text()
        used[page] = set(re.findall(r'import\("\./types\.js"\)\.(\w+)', text))
        assert used[page], f"web/{page} names no type from types.js"
        unknown = used[page] - names
        assert not unknown, f"web/{page} names types web/types.js does not define: {sorted(unknown)}"


def test_the_pages_final_job_states_are_the_schemas():
    for page in ("operator.js", "dashboard.js"):
        text = (web_dir() / page).read_text()
        match = re.search(r"const FINAL_JOB_STATES = new Set\(\[([^\]]*)\]\)", text)
        assert match, f"web/{page} has no FINAL_JOB_STATES"
        states = tuple(re.findall(r'"([^"]+)"', match.group(1)))
        assert states == FINAL_JOB_STATES, (
            f"web/{page} FINAL_JOB_STATES {states} is not server/schemas.py's {FINAL_JOB_STATES}")


def test_the_pages_no_longer_guess_shapes():
    """The fallbacks issue 18 names are gone: one spelling of a job's state, of the cups and of a
    selection's teats; the epipolar curve is the answer's `points`; a job is not polled."""
    operator = (web_dir() / "operator.js").read_text()
    common = (web_dir() / "common.js").read_text()
    assert "findPolyline" not in operator + common
    assert "pollJob" not in operator and "setTimeout(poll" not in operator
    for guess in ("job.status", "t.teat", "teat.teat", "cup_outcomes", "per_cup", "misid.verdict", "response.misid"):
        assert not re.search(rf"(?<![\w.]){re.escape(guess)}\b", operator), guess  # (not dataset.teat)


def test_the_pages_parse_as_javascript():
    node = Path("/usr/bin/node")
    if not node.exists():
        pytest.skip("no node here to parse the pages with")
    for page in PAGES:
        result = subprocess.run([str(node), "--check", str(web_dir() / page)], capture_output=True, text=True)
        assert result.returncode == 0, f"web/{page}: {result.stderr}"
