"""calibrate stage: find the keyboard in the video and map image pixels to the piano frame.

No clicks: frames sampled across the whole video are reduced to a temporal median (hands move,
keys do not; where hands.parquet exists, tracked hand pixels are left out of the median), the
keyboard is detected in it (:mod:`pandora_data.vision.keyboard`), and the MIDI's pitch range picks
the octave when the visible keys alone do not. A manifest ``[songs.keyboard]`` override (four
corners + lowest visible pitch) replaces detection for videos where it fails; a failed or
implausible detection stops the song with one line pointing at that override, never with a wrong
homography.

Outputs: ``keyboard.json`` (see :mod:`pandora_data.tables`) and ``keyboard_overlay.png`` (the key
outlines and C-key labels drawn on the least-occluded sampled frame).

Report keys: ``homography``, ``pitch_range``, ``residual_px``, ``confidence`` (public contract),
plus ``method``, ``frames_used``, ``frame_index``, ``white_keys``, ``black_keys``,
``player_side``, ``image_size``, ``hands_masked``, ``octave_ambiguous`` (the image and the MIDI
together do not settle the octave: align should check it), ``octave_source`` ("image", "midi",
"guess" or "override"), ``octave_candidates`` (placements inside A0..C8 with their MIDI coverage,
best first) and ``detection`` (detector figures).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pandora_data import tables
from pandora_data.config import stage_config
from pandora_data.errors import StageError
from pandora_data.manifest import KeyboardOverride
from pandora_data.runner import ProgressFn, StageContext, StageSpec
from pandora_data.vision import frames as vframes
from pandora_data.vision import keyboard as kb
from pandora_data.workdir import atomic_path, write_json

DEFAULT_SAMPLES = 24  # frames sampled across the video for the median
_HAND_MARGIN = 0.35  # hand mask grows by this fraction of the landmarks' bounding-box diagonal
_DETECTOR_VERSION = 1  # bump when detection changes its output for the same inputs
_OVERRIDE_HINT = ("add a [songs.keyboard] table to the manifest: corners = four [u, v] px "
                  "(front-left, front-right, back-right, back-left, from the player's view) and "
                  "lowest_pitch = MIDI pitch of the leftmost visible white key")


@stage_config("calibrate")
class CalibrateConfig:
    """Options of the calibrate stage (``calibrate.<field>``)."""

    samples: int = DEFAULT_SAMPLES
    """Frames sampled across the video for the temporal median."""
    min_confidence: float = kb.DEFAULT_MIN_CONFIDENCE
    """A detection below this confidence (0..1) is refused (use a manifest [songs.keyboard])."""

    def validate(self) -> None:
        if self.samples < 1:
            raise ValueError(f"calibrate.samples must be >= 1, got {self.samples}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"calibrate.min_confidence must be in 0..1, got "
                             f"{self.min_confidence}")


def _samples(ctx: StageContext) -> int:
    return ctx.config(CalibrateConfig).samples


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    out: dict[str, Path | None] = {"video": ctx.wd.video(), "midi": ctx.wd.midi}
    if ctx.wd.hands.exists():
        out["hands"] = ctx.wd.hands
    return out


def _params(ctx: StageContext) -> dict[str, Any]:
    ov = ctx.song.keyboard
    return {
        "samples": _samples(ctx),
        "min_confidence": ctx.config(CalibrateConfig).min_confidence,
        "override": None if ov is None else {"corners": [list(c) for c in ov.corners],
                                             "lowest_pitch": ov.lowest_pitch},
        "detector_version": _DETECTOR_VERSION,
    }


def _outputs(ctx: StageContext) -> list[Path]:
    return [ctx.wd.keyboard, ctx.wd.keyboard_overlay]


# -- frames ----------------------------------------------------------------------------------------
def sample_frames(video: Path, n: int, progress: ProgressFn | None = None
                  ) -> list[tuple[int, np.ndarray]]:
    """About ``n`` RGB frames spread evenly over the whole video: ``[(frame_index, rgb), ...]``.

    The stride comes from the header's duration and rate; if the header undercounts, the kept set
    is thinned (every other one) whenever it grows past ``2 n``, so memory stays bounded.
    """
    info = vframes.probe(video)
    est = info.duration * info.fps
    if est <= 0:
        est = vframes.count_frames(video)
    stride = max(1, int(est // n))
    factor = 1  # keep every factor-th strided frame
    kept: list[tuple[int, np.ndarray]] = []
    for idx, _, rgb in vframes.iter_frames(video, stride=stride):
        if (idx // stride) % factor:
            continue
        kept.append((idx, rgb))
        if len(kept) > 2 * n:
            kept = kept[::2]
            factor *= 2
        if progress is not None:
            progress("calibrate: sampling frames", n, 1)
    if not kept:
        raise StageError(f"{video}: decodes no frame")
    return kept


def hand_masks(hands_path: Path, indices: list[int], size: tuple[int, int]
               ) -> list[np.ndarray | None]:
    """Per sampled frame, a bool mask of pixels the tracked hands may cover (None: no hands row)."""
    cols, _ = tables.read_table(hands_path)
    fidx = np.asarray(cols["frame_index"], int)
    row_of = {int(f): i for i, f in enumerate(fidx)}
    w, h = size
    out: list[np.ndarray | None] = []
    for idx in indices:
        r = row_of.get(int(idx))
        if r is None:
            out.append(None)
            continue
        mask = np.zeros((h, w), np.uint8)
        for side in tables.HAND_SIDES:
            present = cols.get(f"{side}.present")
            lm = cols.get(f"{side}.landmarks_px")
            if present is None or lm is None or not bool(present[r]):
                continue
            pts = np.asarray(lm[r], float)
            if not np.isfinite(pts).all():
                continue
            hull = cv2.convexHull(np.round(pts).astype(np.int32))
            one = np.zeros((h, w), np.uint8)
            cv2.fillConvexPoly(one, hull, 1)
            # Landmarks are joint centres: grow the hull by the fingers' width and the forearm.
            diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
            k = max(3, int(_HAND_MARGIN * diag) | 1)
            mask |= cv2.dilate(one, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        out.append(mask.astype(bool))
    return out


def _midi_pitches(path: Path) -> list[int]:
    import pretty_midi

    try:
        pm = pretty_midi.PrettyMIDI(str(path))
    except Exception as e:  # noqa: BLE001 - pretty_midi/mido raise many types for bad files
        raise StageError(f"{path}: unreadable MIDI ({type(e).__name__}: {e}); fetch it again or "
                         "fix the manifest's midi field") from None
    return [n.pitch for inst in pm.instruments if not inst.is_drum for n in inst.notes]


def _keyboard_mask(cal: kb.KeyboardCalibration, shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    for k in cal.keys:
        cv2.fillConvexPoly(m, np.round(k.polygon_px).astype(np.int32), 1)
    return m.astype(bool)


def _choose_frame(grays: list[np.ndarray], bg: np.ndarray, region: np.ndarray,
                  masks: list[np.ndarray | None] | None) -> int:
    """Position (in the sample list) of the frame whose keyboard looks most like the median."""
    scores = []
    for i, g in enumerate(grays):
        diff = float(np.mean(np.abs(g[region] - bg[region]))) if region.any() else 0.0
        covered = 0.0
        if masks is not None and masks[i] is not None:
            covered = float(masks[i][region].mean()) if region.any() else 0.0
        scores.append((covered, diff))
    return int(min(range(len(scores)), key=lambda i: scores[i]))


# -- the stage -------------------------------------------------------------------------------------
def calibrate_video(video: Path, midi_pitches: list[int] | None, hands: Path | None,
                    samples: int = DEFAULT_SAMPLES, override: KeyboardOverride | None = None,
                    min_confidence: float = kb.DEFAULT_MIN_CONFIDENCE,
                    progress: ProgressFn | None = None
                    ) -> tuple[kb.KeyboardCalibration, int, np.ndarray, dict[str, Any]]:
    """Calibrates one video.

    Args:
        video: the video file.
        midi_pitches: the song's note pitches (octave choice), or None.
        hands: hands.parquet to mask tracked hands out of the median, or None.
        samples: frames to sample across the video.
        override: the manifest's keyboard override, or None for detection.
        min_confidence: detections below this fail.

    Returns:
        ``(calibration, frame_index, overlay_bgr, extra_report)``.

    Raises:
        StageError: unreadable video, bad override, or no plausible keyboard.
    """
    frames = sample_frames(video, samples, progress)
    indices = [i for i, _ in frames]
    grays = [kb.to_gray(rgb) for _, rgb in frames]
    h, w = grays[0].shape
    masks = hand_masks(hands, indices, (w, h)) if hands is not None else None
    bg = kb.background(grays, masks)
    if override is not None:
        cal = kb.from_corners(bg, override.corners, override.lowest_pitch)
    else:
        cal = kb.detect(bg, midi_pitches, min_confidence=min_confidence)
    pos = _choose_frame(grays, bg, _keyboard_mask(cal, (h, w)), masks)
    frame_bgr = cv2.cvtColor(frames[pos][1], cv2.COLOR_RGB2BGR)
    extra = {"frames_used": len(frames), "hands_masked": masks is not None
             and any(m is not None for m in masks)}
    return cal, indices[pos], kb.draw_overlay(frame_bgr, cal), extra


def run(ctx: StageContext) -> dict[str, Any]:
    video = ctx.wd.video()
    if video is None:
        raise StageError(f"song {ctx.song.id!r}: no fetched video in {ctx.wd.source_dir}; run "
                         "`pandora-data fetch` first")
    params = _params(ctx)
    pitches = _midi_pitches(ctx.wd.midi) if ctx.wd.midi.exists() else None
    hands = ctx.wd.hands if ctx.wd.hands.exists() else None
    try:
        cal, frame_index, overlay, extra = calibrate_video(
            video, pitches, hands, params["samples"], ctx.song.keyboard,
            params["min_confidence"], ctx.progress)
    except kb.KeyboardNotFound as e:
        raise StageError(f"song {ctx.song.id!r}: no keyboard found automatically in "
                         f"{video.name} ({e}); {_OVERRIDE_HINT}") from None
    except StageError as e:
        raise StageError(f"song {ctx.song.id!r}: {e}") from None
    with atomic_path(ctx.wd.keyboard_overlay) as tmp:
        if not cv2.imwrite(str(tmp), overlay):
            raise StageError(f"{ctx.wd.keyboard_overlay}: could not write the overlay PNG")
    doc = cal.to_json(frame_index)
    write_json(ctx.wd.keyboard, doc)
    ctx.log(f"{ctx.song.id}: keyboard {kb.pitch_name(cal.pitch_range[0])}-"
            f"{kb.pitch_name(cal.pitch_range[1])} ({cal.method}), residual "
            f"{cal.residual_px:.2f} px, confidence {cal.confidence:.2f}")
    details = dict(cal.details)
    cands = details.pop("octave_candidates", [])
    ambiguous = bool(details.pop("octave_ambiguous", False))
    source = details.pop("octave_source", "override" if cal.method == "override" else None)
    return {
        "homography": doc["homography"],
        "pitch_range": doc["pitch_range"],
        "residual_px": doc["residual_px"],
        "confidence": doc["confidence"],
        "method": cal.method,
        "frame_index": frame_index,
        "white_keys": cal.n_white,
        "black_keys": cal.n_black,
        "player_side": cal.player_side,
        "image_size": doc["image_size"],
        "octave_ambiguous": ambiguous,
        "octave_source": source,
        "octave_candidates": cands,
        "midi_notes": len(pitches) if pitches is not None else None,
        **extra,
        "detection": details,
    }


STAGE = StageSpec(
    name="calibrate",
    run=run,
    inputs=_inputs,
    outputs=_outputs,
    params=_params,
    applies=lambda song: not song.midi_only,
)
