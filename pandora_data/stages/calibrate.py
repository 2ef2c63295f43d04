"""calibrate stage: find the keyboard in the video and map image pixels to the piano frame.

The algorithm is :mod:`pandora_data.vision.keyboard_video`; options: :class:`CalibrateConfig`.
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

from pandora_data.config import stage_config
from pandora_data.errors import StageError
from pandora_data.runner import StageContext, StageSpec
from pandora_data.vision import keyboard as kb
from pandora_data.vision.keyboard_video import DEFAULT_SAMPLES, calibrate_video
from pandora_data.workdir import atomic_path, write_json

_DETECTOR_VERSION = 1  # bump when detection changes its output for the same inputs
_OVERRIDE_TEMPLATE = ("keyboard = { corners = [[u, v], [u, v], [u, v], [u, v]], "
                      "lowest_pitch = N }")
FAILED_FRAME = "calibrate_failed.png"  # the median frame, to read override corners off


def override_hint(song_id: str, manifest: str, suggestion: str, frame: Path | None) -> str:
    """The exact manifest override to write when automatic calibration fails (one line)."""
    where = f"the [[songs]] entry of {song_id!r} in {manifest}" if manifest.endswith(".toml") \
        else f"a manifest [[songs]] entry for {song_id!r} (a single video cannot take one)"
    look = f" (read the pixels off {frame})" if frame is not None else ""
    if suggestion:
        return (f"check the best guess and add it to {where}: {suggestion}{look}; corners = the "
                "visible white keys' front-left, front-right, back-right, back-left px from the "
                "player's view, lowest_pitch = MIDI pitch of the leftmost visible white key")
    return (f"add to {where}: {_OVERRIDE_TEMPLATE}{look}, with corners = the visible white keys' "
            "front-left, front-right, back-right, back-left px from the player's view and "
            "lowest_pitch = MIDI pitch of the leftmost visible white key (the same table can be "
            "written as [songs.keyboard])")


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
    out: dict[str, Path | None] = {"video": ctx.wd.video(),
                                   "midi": ctx.wd.midi if ctx.song.has_midi else None}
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


def _midi_pitches(path: Path) -> list[int]:
    import pretty_midi

    try:
        pm = pretty_midi.PrettyMIDI(str(path))
    except Exception as e:  # noqa: BLE001 - pretty_midi/mido raise many types for bad files
        raise StageError(f"{path}: unreadable MIDI ({type(e).__name__}: {e}); fetch it again or "
                         "fix the manifest's midi field") from None
    return [n.pitch for inst in pm.instruments if not inst.is_drum for n in inst.notes]


# -- the stage -------------------------------------------------------------------------------------
def run(ctx: StageContext) -> dict[str, Any]:
    video = ctx.wd.video()
    if video is None:
        raise StageError(f"song {ctx.song.id!r}: no fetched video in {ctx.wd.source_dir}; run "
                         "`pandora-data fetch` first")
    params = _params(ctx)
    pitches = (_midi_pitches(ctx.wd.midi) if ctx.song.has_midi and ctx.wd.midi.exists()
               else None)
    hands = ctx.wd.hands if ctx.wd.hands.exists() else None
    try:
        cal, frame_index, overlay, extra = calibrate_video(
            video, pitches, hands, params["samples"], ctx.song.keyboard,
            params["min_confidence"], ctx.progress)
    except kb.KeyboardNotFound as e:
        frame = None
        bg = getattr(e, "background", None)
        if bg is not None:
            frame = ctx.wd.root / FAILED_FRAME
            with atomic_path(frame) as tmp:
                if not cv2.imwrite(str(tmp), np.clip(bg, 0, 255).astype(np.uint8)):
                    frame = None
        hint = override_hint(ctx.song.id, ctx.song.manifest, e.suggestion, frame)
        raise StageError(f"song {ctx.song.id!r}: no keyboard found automatically in "
                         f"{video.name} ({e}); {hint}") from None
    except StageError as e:
        raise StageError(f"song {ctx.song.id!r}: {e}") from None
    (ctx.wd.root / FAILED_FRAME).unlink(missing_ok=True)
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
    version=_DETECTOR_VERSION,
    code=("pandora_data.vision.keyboard_video", "pandora_data.vision.keyboard"),
)
