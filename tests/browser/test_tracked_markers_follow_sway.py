"""On a swaying cow the live tracker's rings move with the teats on both camera feeds.

A seeded cow from the herd sways (three slow sinusoids, drivers/sim/herd.py). The selection goes
through the API as in test_abort_reason.py; then, over ~6 s of the console's clock, each ring the
operator page draws is checked against the tracking message it was drawn from, that message against
the true projections of its own frame, and the rings and the truth must both have moved.
"""

from __future__ import annotations

import urllib.error

import numpy as np
import pytest

from tests.browser.live_selection import cow_on_a_live_page, select_on_a_new_pair

pytestmark = pytest.mark.browser

# Cow 21 of the default herd (herd_seed 0), the cow test_abort_reason.py tracks: sway amplitudes
# 1.4/3.5/1.0 mm (x/y/z), periods 3.4/3.8/6.5 s. At the floor cameras' ~7 px/mm that moves some tip
# by >= 23 px (left) / 24 px (right) in ANY 6 s window (scanned over 120 s of her clock) — far above
# the 1 px required, whatever phase of the sway the test lands on.
SEED, TAG = 21, "SWAY-21"
WINDOW_S = 6.0
CAMS = ("left", "right")

# One synchronous read of the tracking object and of the rings drawn from it: the page sets
# window.mothership.tracking and redraws both overlays in the same task, so no newer pair can slip
# in between (reading them in two calls, as the operator-flow test does, could see a newer ring).
SAMPLE_JS = """() => {
  const t = window.mothership.tracking;
  if (!t || !t.pixels) return null;
  const rings = {};
  for (const cam of ["left", "right"]) {
    rings[cam] = [1, 2, 3, 4].map((n) => {
      const c = document.querySelector(`#feed-${cam} svg circle.tracked[data-teat='${n}']`);
      return c ? [Number(c.getAttribute("cx")), Number(c.getAttribute("cy"))] : null;
    });
  }
  return {frame_id: t.frame_id, time_s: t.time_s, pixels: t.pixels, measured: t.measured, views: t.views, rings};
}"""


def _truth(console, frame_id: int) -> dict | None:
    try:
        return console.api("GET", f"/sim/projections?frame_id={frame_id}")
    except urllib.error.HTTPError as error:
        if 400 <= error.code < 500:
            return None  # that pair has left the buffer: skip the sample
        raise


def test_tracked_rings_follow_the_swaying_teats_on_both_feeds(browser, console):
    context, page = cow_on_a_live_page(browser, console, TAG, SEED)
    try:
        select_on_a_new_pair(console, TAG, SEED)  # true projections + 0.5 px noise, snap off; tracker follows all four

        samples, skipped, last_id = [], 0, None
        while not samples or samples[-1][0]["time_s"] - samples[0][0]["time_s"] < WINDOW_S:
            # the next tracking message the page has drawn (a condition, not a sleep)
            page.wait_for_function("(id) => { const t = window.mothership.tracking; "
                                   "return t && t.pixels && t.frame_id !== id; }", arg=last_id, timeout=30000)
            sample = page.evaluate(SAMPLE_JS)
            last_id = sample["frame_id"]
            truth = _truth(console, sample["frame_id"])
            if truth is not None:
                assert truth["frame_id"] == sample["frame_id"]
                samples.append((sample, truth))
            else:
                skipped += 1  # fail rather than loop for ever if pairs never stay buffered
                assert skipped < 30, f"{skipped} tracked pairs no longer buffered when asked for their truth"
        assert len(samples) >= 5, f"only {len(samples)} tracked pairs in {WINDOW_S} s"

        max_error, motion, errors = 0.0, {}, []
        for cam in CAMS:
            rings, truths = [], []
            for sample, truth in samples:
                for i in range(4):
                    pixel, ring = sample["pixels"][cam][i], sample["rings"][cam][i]
                    # (a) each ring is drawn where the tracker said, in the pair it was drawn from
                    assert (pixel is None) == (ring is None), (cam, i, pixel, ring)
                    if pixel is not None:
                        assert np.allclose(ring, pixel, atol=0.5), (cam, i + 1, sample["frame_id"], ring, pixel)
                    # (b) a tip measured in this image (stereo, or this camera's line of sight) is on
                    # its true projection; a tip not found here is only a prediction, not checked
                    if sample["measured"][i] and (sample["views"] or [None] * 4)[i] in ("stereo", cam, None):
                        error = float(np.linalg.norm(np.subtract(pixel, truth[cam][i])))
                        max_error = max(max_error, error)
                        errors.append(error)
                        # a measurement has a spread (stereo p95 ≈ 0.17 mm ≈ 1.2 px here; one in a few
                        # hundred reaches ~1.7 px): no single one may be off by 3 px (0.4 mm, a ring on
                        # another feature would be tens), and their median must be sub-pixel (below)
                        assert error < 3.0, (cam, i + 1, sample["frame_id"], pixel, truth[cam][i], error)
                rings.append([r if r is not None else [np.nan, np.nan] for r in sample["rings"][cam]])
                truths.append(truth[cam])
            # (c) spread (max − min over the samples) of each teat's cx and cy: rings and truth both moved
            ring_span = np.nanmax(rings, axis=0) - np.nanmin(rings, axis=0)   # (4, 2)
            truth_span = np.nanmax(truths, axis=0) - np.nanmin(truths, axis=0)
            motion[cam] = (float(np.nanmax(ring_span)), float(np.nanmax(truth_span)))
            print(f"{cam}: ring span per teat (px) {np.round(ring_span, 2).tolist()}, "
                  f"truth span {np.round(truth_span, 2).tolist()}")
            assert np.nanmax(ring_span) > 1.0, (cam, ring_span)
            assert np.nanmax(truth_span) > 1.0, (cam, truth_span)
            # the motion is the cow's: the teat whose ring moved most moved as much in truth
            # (within twice a measurement's spread)
            teat, axis = np.unravel_index(np.nanargmax(ring_span), ring_span.shape)
            assert abs(ring_span[teat, axis] - truth_span[teat, axis]) < 3.0, (cam, ring_span, truth_span)
        assert errors and float(np.median(errors)) < 0.75, (len(errors), float(np.median(errors)), max_error)
        span_s = samples[-1][0]["time_s"] - samples[0][0]["time_s"]
        print(f"seed {SEED}: {len(samples)} samples ({skipped} skipped) over {span_s:.2f} s; "
              f"motion (ring, truth) px {motion}; max tracked-vs-truth error {max_error:.3f} px")
    finally:
        context.close()
