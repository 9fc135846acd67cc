"""A selection made through the console's API on a fresh pair, then the live tracker following it:
what the browser tests of tracking and of a job's end start from (the point of those tests is the
page, not the clicks)."""

from __future__ import annotations

import numpy as np

from tests.waiting import wait_for


def frame_id(console) -> int:
    latest = console.api("GET", "/cameras")["latest_frame_id"]
    return -1 if latest is None else latest  # None: no pair grabbed yet


def select_on_a_new_pair(console, tag: str, seed: int) -> dict:
    """Clicks 0.5 px from the true tips of a pair rendered after the cow `tag` arrived (not snapped),
    then the live tracker following all four tips in newer pairs (Apply is refused until it does)."""
    before = frame_id(console)
    fresh = wait_for(lambda: frame_id(console) > before + 1 and frame_id(console), timeout_s=30.0,
                     what="a pair rendered after the cow arrived", poll_s=0.05)
    truth = console.api("GET", f"/sim/projections?frame_id={fresh}")
    rng = np.random.default_rng(seed)
    selection = console.api("POST", "/selection", {
        "frame_id": truth["frame_id"], "snap": False,
        "left": (np.array(truth["left"]) + rng.normal(0.0, 0.5, (4, 2))).tolist(),
        "right": (np.array(truth["right"]) + rng.normal(0.0, 0.5, (4, 2))).tolist()})
    wait_for(lambda: (t := console.api("GET", "/state")["tracking"]) and t.get("cow") == tag and t.get("following")
             and t.get("time_s", -1.0) > selection["timestamp_s"] and all(t.get("measured", [])),
             timeout_s=60.0, what="the tracker following all four tips", poll_s=0.1)
    return selection


def cow_on_a_live_page(browser, console, tag: str, seed: int):
    """Once the lab's bring-up has ended (Apply is refused until then), the herd's cow `seed` arrives as
    `tag` and an operator page is signed in and live: (context, page)."""
    from tests.browser.conftest import sign_in  # noqa: PLC0415 - the fixtures' module

    wait_for(lambda: (s := console.api("GET", "/state"))["bringup"].get("state") != "running"
             and not s.get("apply_blockers"), timeout_s=90.0, what="the lab's bring-up to end", poll_s=0.2)
    console.api("POST", "/sim/cow", {"seed": seed})
    console.api("POST", f"/cows/{tag}/arrive")
    context, page = sign_in(browser, console, console.admin_token)
    page.on("pageerror", lambda error: print(f"page error: {error}"))
    page.wait_for_function("document.getElementById('ws-status').textContent.includes('live')", timeout=15000)
    return context, page
