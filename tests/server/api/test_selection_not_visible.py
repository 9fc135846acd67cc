"""POST /api/v1/selection with a teat not visible in one image (`null` in place of its [u, v])
against a real simulated lab and real SQLite: the cow's stored pattern places it ("pattern"),
without one the selection is refused naming the field; the rest is validated as before."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.server.api.conftest import Console
from tests.server.api.test_api import request, true_selection, truth_tips


def arrive(console: Console, tag: str, pattern_tips_mm: list | None = None) -> dict:
    """The real path: store her pattern (PUT /cows/{tag}/pattern) if given, then she arrives."""
    if pattern_tips_mm is not None:
        stored = request(console, "PUT", f"/api/v1/cows/{tag}/pattern", "operator", {"tips_mm": pattern_tips_mm})
        assert stored.status_code == 200, stored.text
    cow = request(console, "POST", f"/api/v1/cows/{tag}/arrive", "operator")
    assert cow.status_code == 200, cow.text
    assert cow.json()["in_stall"] is True and (cow.json()["pattern"] is not None) == (pattern_tips_mm is not None)
    return cow.json()


def select(console: Console, body: dict):
    return request(console, "POST", "/api/v1/selection", "operator", body)


@pytest.mark.parametrize("side,index", [("right", 0), ("left", 1)])
def test_a_teat_not_visible_in_one_image_is_placed_from_her_stored_pattern(console, side, index):
    tips = np.array(truth_tips(console))
    arrive(console, f"PATTERNED-{side}", tips.tolist())
    body = true_selection(console)
    body[side][index] = None
    answer = select(console, body)
    assert answer.status_code == 200, answer.text
    result = answer.json()
    sources = {t["id"]: t["source"] for t in result["teats"]}
    assert sources == {k: ("pattern" if k == index + 1 else "stereo") for k in (1, 2, 3, 4)}, sources
    for teat, tip in zip(result["teats"], tips):
        assert np.linalg.norm(np.array(teat["robot_mm"]) - tip) < 3.0, (teat, tip)
    assert result["pixels"][side]["raw"][index] is None  # what was sent: not visible
    other = "left" if side == "right" else "right"
    assert result["pixels"][other]["raw"] == body[other]
    assert result["usable"] is True and result["placement"]["reachable"] is True
    # Recorded as sent, in the real SQLite session record.
    row = console.services.db.connection().execute(
        "SELECT data_json FROM session_records WHERE id = ?", (result["selection_id"],)).fetchone()
    assert json.loads(row["data_json"])["teats"][index]["source"] == "pattern"


def test_snap_skips_a_teat_that_is_not_visible(console):
    arrive(console, "PATTERNED-SNAP", truth_tips(console))
    body = true_selection(console)
    body["right"][2] = None
    body["snap"] = True
    answer = select(console, body)
    assert answer.status_code == 200, answer.text
    snaps = answer.json()["pixels"]["right"]["snap"]
    assert snaps[2] == {"found": False, "moved_px": 0.0, "reason": "not visible"}
    assert all(s["found"] for k, s in enumerate(snaps) if k != 2)
    assert answer.json()["teats"][2]["source"] == "pattern"


def test_all_clicked_in_both_images_is_stereo_for_every_teat(console):
    arrive(console, "PATTERNED-ALL", truth_tips(console))
    answer = select(console, true_selection(console))
    assert answer.status_code == 200, answer.text
    assert [t["source"] for t in answer.json()["teats"]] == ["stereo"] * 4


def test_not_visible_without_a_stored_pattern_is_422_naming_the_field(console):
    arrive(console, "NO-PATTERN-YET")
    body = true_selection(console)
    body["right"][0] = None
    answer = select(console, body)
    assert answer.status_code == 422, answer.text
    message = answer.json()["message"]
    assert message.startswith("right[0]: ") and "pattern" in message, message
    assert answer.json()["detail"][0]["loc"] == ["right[0]"]


def test_a_teat_not_visible_in_either_image_is_422_naming_the_field(console):
    arrive(console, "PATTERNED-BOTH", truth_tips(console))
    body = true_selection(console)
    body["left"][3] = None
    body["right"][3] = None
    answer = select(console, body)
    assert 400 <= answer.status_code < 500, answer.text
    message = answer.json()["message"]
    assert message.split(": ", 1)[0] in ("left[3]", "right[3]"), message


def test_fewer_than_two_teats_in_both_images_is_4xx_naming_the_images(console):
    arrive(console, "PATTERNED-FEW", truth_tips(console))
    body = true_selection(console)
    body["right"][0] = body["right"][1] = body["left"][2] = None  # only teat 4 is in both
    answer = select(console, body)
    assert 400 <= answer.status_code < 500, answer.text
    message = answer.json()["message"]
    assert message.startswith(("left", "right")) and "pixels_" not in message.split(": ", 1)[0], message


BAD = {
    "a half pixel": (lambda b: b["left"].__setitem__(1, [5.0]), "left"),
    "a null coordinate": (lambda b: b["right"].__setitem__(1, [None, 5.0]), "right"),
    "a string for a missing teat": (lambda b: b["right"].__setitem__(0, "not visible"), "right"),
    "three entries and a null": (lambda b: b.update(left=b["left"][:2] + [None]), "left"),
    "the null teat's partner outside the image": (
        lambda b: (b["right"].__setitem__(0, None), b["left"].__setitem__(0, [2000.0, 10.0])), "left[0]"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_everything_but_a_whole_null_pixel_is_validated_as_before(console, case):
    arrive(console, "PATTERNED-BAD", truth_tips(console))
    change, field = BAD[case]
    body = true_selection(console)
    change(body)
    answer = select(console, body)
    assert answer.status_code == 422, answer.text
    assert answer.json()["message"].startswith(field), answer.json()
