"""A teat not visible in one image, in a real browser against the real console: the operator
marks it (the "Not visible" button or N), the pick list says so, the selection goes out with
null there, and the results show that teat placed from the cow's stored pattern; undo takes a
mark back like a click. The cow's pattern is stored and she arrives through the real API and page.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.browser.conftest import sign_in
from tests.browser.test_operator_flow import fit, pixel_to_client, zoom_at

pytestmark = pytest.mark.browser

TAG = "NV-1"


@pytest.fixture(scope="module")
def operator(browser, console):
    context, page = sign_in(browser, console, console.admin_token)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
    try:
        yield page
    finally:
        context.close()
    assert not errors, f"page errors: {errors}"


def her_pattern_is_stored_and_she_arrives(page, console) -> None:
    console.api("PUT", f"/cows/{TAG}/pattern", {"tips_mm": console.api("GET", "/sim/truth")["tips_mm"]})
    page.fill("#cow-tag", TAG)
    page.click("#cow-arrive")
    page.wait_for_function(
        "(tag) => document.getElementById('cow-status').textContent.includes(`${tag} is in the stall`)", arg=TAG)
    assert "stored teat pattern" in page.locator("#cow-status").inner_text()


def freeze(page, console) -> dict:
    """Freeze both feeds; the true tips' pixels in that frame pair (GET /sim/projections)."""
    if not page.evaluate("window.mothership.frozen"):
        # a live frame on both feeds first: on a loaded host the first pair can come after the page is
        # ready, and a freeze before it is refused ("no frame has been grabbed yet")
        page.wait_for_function("['left', 'right'].every((cam) => "
                               "document.querySelector(`#feed-${cam} img.frame`).naturalWidth > 0)", timeout=60000)
        page.keyboard.press("f")
        page.wait_for_function("window.mothership.frozen === true")
    for cam in ("left", "right"):
        page.wait_for_function("(cam) => { const i = document.querySelector(`#feed-${cam} img.frame`); "
                               "return i.complete && i.naturalWidth > 0 && i.src.includes('frame.png'); }", arg=cam)
    frame_id = page.evaluate("window.mothership.frameId")
    projections = console.api("GET", f"/sim/projections?frame_id={frame_id}")
    assert projections["frame_id"] == frame_id
    return projections


def click_tip(page, cam: str, teat: int, projections: dict) -> None:
    """Select the teat (its key) and click its true tip zoomed in, as an operator does."""
    page.keyboard.press(str(teat))
    u, v = projections[cam][teat - 1]
    fit(page)
    x, y = pixel_to_client(page, cam, u, v)
    zoom_at(page, cam, x, y, 12.0)
    x, y = pixel_to_client(page, cam, u, v)
    page.mouse.click(x, y)
    page.wait_for_function("([cam, i]) => window.mothership.picks[cam][i] !== null", arg=[cam, teat - 1])
    fit(page)


def pick_cell(page, teat: int, cam: str) -> str:
    column = 1 if cam == "left" else 2
    return page.locator("#pick-table tbody tr").nth(teat - 1).locator("td").nth(column).inner_text()


def test_teat_1_not_visible_in_the_right_image_is_placed_from_her_pattern(operator, console):
    page = operator
    her_pattern_is_stored_and_she_arrives(page, console)
    projections = freeze(page, console)
    truth = np.asarray(console.api("GET", "/sim/truth")["tips_mm"], dtype=float)

    click_tip(page, "left", 1, projections)
    # Teat 1 now needs the right image: the button marks it not visible there.
    assert page.evaluate("window.mothership.teat") == 1
    assert "N: not visible in the right image" in page.locator("#pick-hint").inner_text()
    page.click("#not-visible")
    page.wait_for_function("window.mothership.hidden.right[0] === true")
    assert page.evaluate("window.mothership.picks.right[0]") is None
    assert pick_cell(page, 1, "right") == "teat 1 · not visible"
    assert "not-visible" in page.locator("#pick-table tbody tr").nth(0).locator("td").nth(2).get_attribute("class")
    assert page.evaluate("window.mothership.teat") == 2, "after the mark the next teat is selected, as after a click"
    assert page.locator("#selection-status").inner_text() == "6 clicks needed"

    for teat in (2, 3, 4):
        for cam in ("left", "right"):
            click_tip(page, cam, teat, projections)
    page.wait_for_function("window.mothership.selection && window.mothership.selection.teats", timeout=15000)
    selection = page.evaluate("window.mothership.selection")
    assert selection["cow"] == TAG
    assert selection["pixels"]["right"]["raw"][0] is None, "the selection was not sent with null for teat 1 right"
    assert [t["source"] for t in sorted(selection["teats"], key=lambda t: t["id"])] == \
        ["pattern", "stereo", "stereo", "stereo"]
    measured = np.asarray([t["robot_mm"] for t in sorted(selection["teats"], key=lambda t: t["id"])], dtype=float)
    errors = np.linalg.norm(measured - truth, axis=1)
    assert np.all(errors < 5.0), f"robot-frame errors {np.round(errors, 2)} mm"

    # What the operator reads: teat 1's row says "pattern", marked apart; the others "stereo".
    rows = page.locator("#results tbody tr")
    assert rows.count() == 4
    sources = [rows.nth(i).locator("td.source").inner_text() for i in range(4)]
    assert sources == ["pattern", "stereo", "stereo", "stereo"]
    assert "from-pattern" in rows.nth(0).get_attribute("class")
    assert "pattern" in rows.nth(0).locator("td.source").get_attribute("class")
    assert "from-pattern" not in (rows.nth(1).get_attribute("class") or "")
    assert "teat 1 (not visible in the right image)" in page.locator("#sources").inner_text()
    assert page.locator("#selection-status").inner_text() == "plan ready"
    # Markers: four clicks in the left image, three in the right; teat 1's estimate drawn as a pattern one.
    assert page.locator("#feed-left svg g.marker").count() == 4
    assert page.locator("#feed-right svg g.marker").count() == 3
    assert page.locator("#feed-right svg g.estimate.t1.pattern").count() == 1
    page.screenshot(path="/tmp/mothership-operator-not-visible.png")


def test_undo_takes_back_a_not_visible_mark(operator, console):
    page = operator
    page.keyboard.press("c")
    page.wait_for_function("window.mothership.hidden.right.every((h) => h === false)")
    assert page.locator("#results tbody tr").count() == 0
    projections = freeze(page, console)

    # A mark on an empty slot (the N key), then undo: the slot is empty again and teat 1 selected.
    click_tip(page, "left", 1, projections)
    page.keyboard.press("n")
    page.wait_for_function("window.mothership.hidden.right[0] === true && window.mothership.teat === 2")
    assert pick_cell(page, 1, "right") == "teat 1 · not visible"
    page.keyboard.press("z")
    page.wait_for_function("window.mothership.hidden.right[0] === false")
    assert page.evaluate("window.mothership.picks.right[0]") is None
    assert page.evaluate("window.mothership.teat") == 1
    assert pick_cell(page, 1, "right") == "—"
    assert "click teat 1 in the right image" in page.locator("#pick-hint").inner_text()
    assert page.evaluate("window.mothership.picks.left[0]") is not None, "undo took back more than the mark"

    # A mark over a click (teat 1 placed in both: N marks the image the pointer is over), then undo:
    # the click comes back.
    click_tip(page, "right", 1, projections)
    clicked = page.evaluate("window.mothership.picks.right[0]")
    box = page.locator("#feed-right .viewport").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.keyboard.press("1")
    page.keyboard.press("n")
    page.wait_for_function("window.mothership.hidden.right[0] === true")
    assert page.evaluate("window.mothership.picks.right[0]") is None
    page.keyboard.press("z")
    page.wait_for_function("window.mothership.hidden.right[0] === false && window.mothership.picks.right[0] !== null")
    assert page.evaluate("window.mothership.picks.right[0]") == clicked

    # With every teat clicked in both images after the undo, no null goes out: all four are stereo.
    for teat in (2, 3, 4):
        for cam in ("left", "right"):
            click_tip(page, cam, teat, projections)
    page.wait_for_function("window.mothership.selection && window.mothership.selection.teats", timeout=15000)
    selection = page.evaluate("window.mothership.selection")
    assert selection["pixels"]["right"]["raw"][0] is not None
    assert [t["source"] for t in selection["teats"]] == ["stereo"] * 4
    assert page.locator("#sources").inner_text() == ""
