"""From raw detections to the player's two hands: side labels, gap filling, smoothing.

Composes the steps of :mod:`pandora_data.vision.hands` over the output of
:mod:`pandora_data.vision.landmarker`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pandora_data.tables import HAND_SIDES
from pandora_data.vision import hands
from pandora_data.vision.landmarker import NUM_HANDS, RawDetections


@dataclass
class TrackResult:
    """Per side (``HAND_SIDES``) the labelled, gap-filled, smoothed arrays, and their figures.

    Attributes:
        sides: side -> per-frame arrays.
        frames_with_hands: "0"/"1"/"2" -> frames with that many hands detected.
        frames_with_hands_present: the same after gap filling.
        gaps: side -> gap counts (gaps, gaps_filled, frames_filled, frames_missing).
        assignment: tracklet figures of :func:`pandora_data.vision.hands.assign_sides`.
    """

    sides: dict[str, hands.SideArrays]
    frames_with_hands: dict[str, int]
    frames_with_hands_present: dict[str, int]
    gaps: dict[str, dict[str, int]]
    assignment: dict[str, int]


def label_tracks(raw: RawDetections, max_gap: int, smoothing: hands.OneEuroParams | None,
                 palm_facing_camera: bool = False) -> TrackResult:
    """Left/right labels by geometry + motion, gap filling and optional smoothing."""
    n = len(raw.frame_index)
    assignment = hands.assign_sides(raw.per_frame(), raw.frame_index, palm_facing_camera)
    sides = {s: hands.SideArrays.empty(n) for s in HAND_SIDES}
    detected = np.zeros(n, np.int64)
    for i, out in enumerate(assignment.sides):
        for s, d in out.items():
            if d is not None:
                sides[s].set(i, d)
                detected[i] += 1
    gaps: dict[str, dict[str, int]] = {}
    for s, arr in sides.items():
        missing_runs = hands.true_runs(~arr.present)
        g, f = hands.fill_gaps(arr, max_gap)
        gaps[s] = {"gaps": len(missing_runs), "gaps_filled": g, "frames_filled": f,
                   "frames_missing": int((~arr.present).sum())}
        if smoothing is not None:
            hands.smooth(arr, raw.timestamp, smoothing)
    present = sum(arr.present.astype(np.int64) for arr in sides.values())
    return TrackResult(
        sides=sides,
        frames_with_hands={str(k): int((detected == k).sum()) for k in range(NUM_HANDS + 1)},
        frames_with_hands_present={str(k): int((present == k).sum()) for k in range(NUM_HANDS + 1)},
        gaps=gaps, assignment={"tracklets": assignment.tracklets,
                               "duplicates_dropped": assignment.duplicates,
                               "against_own_chirality": assignment.against_chirality,
                               "side_conflicts_dropped": assignment.conflicts})
