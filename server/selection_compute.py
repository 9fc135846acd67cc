"""One selection: snap each click to its hole (optional), then estimate (server/estimation.py).

Snapping works on a small window of the image around each click (`image_windows`), which gives
the same pixel as snapping in the whole image (tests/server/api/test_api.py checks it) and keeps
the work independent of the frame size. A teat not visible in an image (a NaN row) has no window
and is not snapped: its snap report says "not visible". (A worker process for this was tried: in
an A/B run of `mothership bench --only server` it did not lower the latency; most of the time is
the optimal triangulation's iterations on snapped pixels, not contention with the server's other
threads.)
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["compute_selection", "image_windows"]

WINDOW_MARGIN_PX = 4


def image_windows(image: np.ndarray, pixels: np.ndarray,
                  radius_px: float) -> list[tuple[np.ndarray, tuple[int, int]] | None]:
    """For each click, the image window that snap_to_hole looks at (plus a margin) and its offset
    (u0, v0): snapping in the window and adding the offset equals snapping in the whole image.
    None for a NaN row (the teat is not visible in this image)."""
    height, width = image.shape[:2]
    half = int(np.ceil(radius_px)) + WINDOW_MARGIN_PX
    windows: list[tuple[np.ndarray, tuple[int, int]] | None] = []
    for u, v in pixels:
        if not (np.isfinite(u) and np.isfinite(v)):
            windows.append(None)
            continue
        u0, v0 = max(0, int(np.floor(u)) - half), max(0, int(np.floor(v)) - half)
        u1, v1 = min(width, int(np.floor(u)) + half + 2), min(height, int(np.floor(v)) + half + 2)
        windows.append((np.ascontiguousarray(image[v0:v1, u0:u1]), (u0, v0)))
    return windows


def compute_selection(rig: Any, effector: Any, raw: dict[str, np.ndarray], windows: dict[str, list] | None, *,
                      snap_radius_px: float, method: str, sigma_px: float, cow_pattern: Any, clearance_mm: float,
                      frame_id: int) -> tuple[Any, dict[str, np.ndarray], dict[str, list[dict[str, Any]]]]:
    """(SelectionResult, used pixels per side, snap reports per side). A NaN row in raw[side]: that
    teat is not visible in that image. Raises ValueError for bad input."""
    from server.estimation import estimate_selection  # noqa: PLC0415

    used = {side: np.array(raw[side], dtype=np.float64) for side in ("left", "right")}
    snaps: dict[str, list[dict[str, Any]]] = {"left": [], "right": []}
    if windows is not None:
        from core.vision.snap_to_tip import snap_to_hole  # noqa: PLC0415

        for side in ("left", "right"):
            for index, entry in enumerate(windows[side]):
                if entry is None:
                    snaps[side].append({"found": False, "moved_px": 0.0, "reason": "not visible"})
                    continue
                window, (u0, v0) = entry
                local = used[side][index] - (u0, v0)
                result = snap_to_hole(window, local, search_radius_px=snap_radius_px)
                snaps[side].append({"found": bool(result.found), "moved_px": round(float(result.moved_px), 3),
                                    "reason": getattr(result, "reason", None)})
                if result.found:
                    used[side][index] = np.asarray(result.pixel, dtype=np.float64) + (u0, v0)
    result = estimate_selection(rig, effector, used["left"], used["right"], method=method, sigma_px=sigma_px,
                                cow_pattern=cow_pattern, clearance_mm=clearance_mm, frame_id=frame_id)
    return result, used, snaps
