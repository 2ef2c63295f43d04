"""Keyboard detection on rendered keyboards with known geometry, and the manual override."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pandora_data import piano
from pandora_data.errors import StageError
from pandora_data.vision import keyboard as kb
from tests.data.keyboard_views import DOCUMENTED_KEYS, view

W, H = 640, 360


def white_points(lo: int, hi: int) -> np.ndarray:
    """Piano-frame points on every white key of lo..hi: front strip and back part (m)."""
    pts = []
    for p in range(lo, hi + 1):
        if not piano.is_black(p):
            y = kb._key_y(p)
            pts += [(0.06, y), (0.03, y), (-0.06, y)]
    return np.array(pts)


def add_hands(img: np.ndarray, rng: np.random.Generator, n: int = 2) -> np.ndarray:
    out = img.copy()
    h, w = img.shape[:2]
    for _ in range(n):
        c = (int(rng.uniform(0.2, 0.8) * w), int(rng.uniform(0.25, 0.75) * h))
        axes = (int(0.06 * w), int(0.12 * h))
        cv2.ellipse(out, c, axes, rng.uniform(0, 180), 0, 360, (120, 150, 200), -1)
    return out


def max_px_error(cal: kb.KeyboardCalibration, g_true: np.ndarray, lo: int, hi: int) -> float:
    pts = white_points(lo, hi)
    return float(np.abs(cal.to_image(pts) - kb._apply(g_true, pts)).max())


# Player at the bottom, keys C2..C6, perspective; hands move across the frames.
PARTIAL = (36, 84, [(40, 262), (600, 272), (585, 150), (52, 138)])


@pytest.fixture(scope="module")
def partial_background() -> tuple[np.ndarray, np.ndarray]:
    lo, hi, corners = PARTIAL
    g = view(lo, hi, corners)
    img = kb.render_model_keyboard(g, (W, H), (lo, hi))
    rng = np.random.default_rng(1)
    frames = [kb.to_gray(add_hands(img, rng)) for _ in range(9)]
    return kb.background(frames), g


def test_partial_keyboard_under_perspective_with_hands(partial_background):
    bg, g = partial_background
    lo, hi, _ = PARTIAL
    cal = kb.detect(bg, midi_pitches=list(range(40, 80)))
    assert cal.method == "auto"
    assert cal.pitch_range == (lo, hi)
    assert [k.pitch for k in cal.keys] == list(range(lo, hi + 1))
    assert all(k.black == piano.is_black(k.pitch) for k in cal.keys)
    assert (cal.n_white, cal.n_black) == (29, 20)
    assert cal.player_side == "bottom"
    assert max_px_error(cal, g, lo, hi) < 0.6
    assert cal.residual_px < 0.5
    assert 0.7 < cal.confidence <= 1.0
    # C2..C6 also fits one or two octaves up or down: the MIDI's range decided, and says so.
    cands = cal.details["octave_candidates"]
    assert len(cands) > 1 and cands[0]["pitch_range"] == [lo, hi]
    assert cands[0]["midi_coverage"] == 1.0 > cands[1]["midi_coverage"]
    assert cal.details["octave_ambiguous"] is False
    assert cal.details["octave_source"] == "midi"


def test_partial_keyboard_without_midi_is_flagged_ambiguous(partial_background):
    bg, _ = partial_background
    cal = kb.detect(bg, midi_pitches=None)
    assert cal.details["octave_ambiguous"] is True
    assert cal.details["octave_source"] == "guess"
    # pitch classes are still right whatever octave was picked
    assert (cal.pitch_range[0] - PARTIAL[0]) % 12 == 0


def test_full_keyboard_rotated_180():
    # The pianist at the top of the image, like the real overhead fixtures: C8 is on the left.
    lo, hi = piano.LOWEST_PITCH, piano.HIGHEST_PITCH
    g = view(lo, hi, [(626, 80), (12, 74), (14, 172), (629, 178)])
    img = kb.render_model_keyboard(g, (W, H))
    cal = kb.detect(img, midi_pitches=None)
    assert cal.pitch_range == (lo, hi)
    assert cal.player_side == "top"
    assert (cal.n_white, cal.n_black) == (52, 36)
    assert cal.details["octave_candidates"][0]["pitch_range"] == [21, 108]
    assert len(cal.details["octave_candidates"]) == 1  # all 88 keys: no octave choice left
    assert cal.details["octave_source"] == "image"
    leftmost = min(cal.keys, key=lambda k: k.polygon_px[:, 0].mean())
    assert leftmost.pitch == hi
    assert max_px_error(cal, g, lo, hi) < 0.6


def test_vertical_keyboard_player_on_the_right():
    lo, hi = 48, 84
    g = view(lo, hi, [(295, 600), (300, 40), (185, 35), (180, 605)])
    img = kb.render_model_keyboard(g, (H, W), (lo, hi))
    cal = kb.detect(img, midi_pitches=[60, 64, 67])
    assert cal.pitch_range == (lo, hi)
    assert cal.player_side == "right"
    assert max_px_error(cal, g, lo, hi) < 0.6


def test_homography_maps_pixels_to_the_piano_frame(partial_background):
    bg, g = partial_background
    cal = kb.detect(bg, midi_pitches=list(range(40, 80)))
    geo = piano.geometry()
    k = piano.pitch_to_key(60)
    centre = geo.center[k, :2]
    uv = kb._apply(g, centre[None])[0]  # where C4's centre is in the image
    xy = cal.to_piano(uv)
    assert np.abs(xy - centre).max() < 0.002  # metres
    assert geo.key_at(*xy) == k


def test_background_ignores_masked_pixels():
    frames = [np.full((4, 5), 200.0) for _ in range(6)]
    masks = [np.zeros((4, 5), bool) for _ in range(6)]
    for i in range(4):  # a hand sits on pixel (1, 1) in 4 of 6 frames: the plain median fails
        frames[i][1, 1] = 30.0
        masks[i][1, 1] = True
    assert kb.background(frames)[1, 1] == 30.0
    assert kb.background(frames, masks)[1, 1] == 200.0


def test_no_keyboard_is_a_clear_error():
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.uint8), (7, 7), 0)
    with pytest.raises(kb.KeyboardNotFound) as e:
        kb.detect(noise)
    assert isinstance(e.value, StageError)
    assert str(e.value) and "\n" not in str(e.value)


def test_evenly_spaced_bars_are_not_black_keys():
    # Like a keyboard's back half, but a row of evenly spaced bars lacks the 2-3 grouping.
    img = np.full((H, W), 60, np.uint8)
    cv2.rectangle(img, (30, 120), (610, 250), 230, -1)
    for u in range(40, 600, 16):
        cv2.rectangle(img, (u, 120), (u + 7, 200), 20, -1)
    with pytest.raises(kb.KeyboardNotFound, match="grouping"):
        kb.detect(img)


def test_override_from_exact_corners_reproduces_the_view():
    lo, hi, corners = PARTIAL
    g = view(lo, hi, corners)
    img = kb.render_model_keyboard(g, (W, H), (lo, hi))
    cal = kb.from_corners(img, corners, lo)
    assert cal.method == "override"
    assert cal.pitch_range == (lo, hi)
    assert cal.player_side == "bottom"
    assert max_px_error(cal, g, lo, hi) < 1e-6
    assert cal.details["features"] > 50 and cal.residual_px < 0.6 and cal.confidence > 0.7


def test_override_counts_white_keys_from_the_image_not_the_aspect():
    # A strongly foreshortened view: the corners' aspect misjudges the key count, the keys don't.
    lo, hi = 48, 72
    corners = [(60, 320), (580, 320), (560, 170), (80, 170)]
    g = view(lo, hi, corners)
    img = kb.render_model_keyboard(g, (W, H), (lo, hi))
    cal = kb.from_corners(img, corners, lo)
    assert round(cal.details["white_keys_from_aspect"]) != 15
    assert cal.pitch_range == (lo, hi)


def test_override_rejects_bad_input():
    img = np.full((H, W, 3), 128, np.uint8)
    good = PARTIAL[2]
    with pytest.raises(StageError, match="black key"):
        kb.from_corners(img, good, 61)
    with pytest.raises(StageError, match="convex"):
        kb.from_corners(img, [good[0], good[2], good[1], good[3]], 36)


def test_json_document_and_overlay(partial_background):
    bg, _ = partial_background
    cal = kb.detect(bg, midi_pitches=list(range(40, 80)))
    doc = cal.to_json(frame_index=7)
    assert set(doc) == DOCUMENTED_KEYS
    assert doc["frame_index"] == 7 and doc["image_size"] == [W, H]
    assert np.asarray(doc["homography"]).shape == (3, 3)
    assert len(doc["keys"]) == PARTIAL[1] - PARTIAL[0] + 1
    assert all(np.asarray(k["polygon_px"]).shape == (4, 2) for k in doc["keys"])
    ov = kb.draw_overlay(cv2.cvtColor(bg.astype(np.uint8), cv2.COLOR_GRAY2BGR), cal)
    assert ov.shape[1] >= 1280  # enlarged so one-pixel gaps stay visible
    green = (ov[..., 1] > 150) & (ov[..., 0] < 80) & (ov[..., 2] < 80)
    assert green.sum() > 1000
    assert kb.pitch_name(60) == "C4" and kb.pitch_name(21) == "A0"


@pytest.fixture(scope="module")
def t13_background():
    """The median background of a real overhead clip (8 frames) and its MIDI's pitches."""
    from pandora_data.stages.calibrate import _midi_pitches
    from pandora_data.vision.keyboard_video import sample_frames
    from tests.conftest import fixture_path

    video = fixture_path("piano/overhead_flipped_t13.wmv")
    frames = sample_frames(video, 8)
    bg = kb.background([kb.to_gray(rgb) for _, rgb in frames])
    return bg, _midi_pitches(fixture_path("piano/overhead_flipped_t13.mid"))


def test_real_keyboard_cut_by_the_frame_edge_calibrates(t13_background):
    """Cut 1.5 % off the frame where A0 is: the walk ran one key past the piano's end ("89 keys
    seen: more than a piano has"); the visible keys must still calibrate, inside A0..C8."""
    bg, pitches = t13_background
    w = bg.shape[1]
    cut = bg[:, : w - int(0.015 * w)]
    cal = kb.detect(cut, pitches)
    lo, hi = cal.pitch_range
    assert piano.LOWEST_PITCH <= lo and hi <= piano.HIGHEST_PITCH
    assert hi - lo + 1 >= 80 and cal.confidence >= kb.DEFAULT_MIN_CONFIDENCE
    assert cal.details["keys_trimmed"] <= 3
    # the keys left of the cut are where the uncut view puts them (within a fraction of a key)
    full = kb.detect(bg, pitches)
    xy = np.array([[0.0, -0.3], [0.0, 0.0], [0.0, 0.3]])
    err = np.abs(cal.to_image(xy) - full.to_image(xy)).max()
    assert err < 0.5 * full.details["white_key_px"]
    line = cal.override_toml()
    assert line.startswith("keyboard = { corners = [[") and f"lowest_pitch = {lo}" in line


def test_real_keyboard_partly_hidden_calibrates(t13_background):
    """A grey block (a music stand, a hand) over a tenth of the keys: still the whole keyboard."""
    bg, pitches = t13_background
    full = kb.detect(bg, pitches)
    hidden = bg.copy()
    u = np.array([k.polygon_px[:, 0].mean() for k in full.keys])
    v = np.concatenate([k.polygon_px[:, 1] for k in full.keys])
    u0, u1 = np.percentile(u, 45), np.percentile(u, 55)
    hidden[int(v.min()):int(v.max()) + 1, int(u0):int(u1)] = float(np.median(bg))
    cal = kb.detect(hidden, pitches)
    assert cal.pitch_range == full.pitch_range
