"""depth stage: camera from the homography, keyboard calibration of relative depth, fingertip
lifting, the Depth Anything backend (a tiny random model saved and loaded offline), end to end."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pandora_data import piano, runner, tables
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.runner import StageContext
from pandora_data.stages import depth as stage
from pandora_data.vision import camera, depth_fit, lifting
from pandora_data.vision import depth as backends
from pandora_data.workdir import SongDir, write_json
from tests.conftest import write_noise_video

W, H = 640, 320
FOCAL = 0.8 * W
TILT_DEG = 25.0
CAM_CENTER = np.array([0.42, 0.0, 0.75])  # on the player's side, above the keys (piano frame, m)
WHITE_TOP = 0.0225
HALF_T = lifting.FINGER_HALF_THICKNESS_M


# -- a synthetic pinhole scene -------------------------------------------------------------
def _camera() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K, R (piano -> camera), t for a camera looking down and away from the player."""
    th = np.radians(TILT_DEG)
    fwd = np.array([-np.sin(th), 0.0, -np.cos(th)])
    right = np.array([0.0, 1.0, 0.0])
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    K = np.array([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1.0]])
    return K, R, -R @ CAM_CENTER


def _project(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) piano points -> (..., 2) pixels and (...) camera depth Z."""
    K, R, t = _camera()
    pc = p @ R.T + t
    uvw = pc @ K.T
    return uvw[..., :2] / uvw[..., 2:3], pc[..., 2]


def _homography() -> np.ndarray:
    """Image -> piano (x, y) on the white-key-top plane, from the camera."""
    K, R, t = _camera()
    hinv = K @ np.column_stack([R[:, 0], R[:, 1], R[:, 2] * WHITE_TOP + t])
    Hm = np.linalg.inv(hinv)
    return Hm / Hm[2, 2]


def _keyboard() -> dict:
    geo = piano.geometry()
    keys = []
    for k in range(piano.NUM_KEYS):
        c, h = geo.center[k], geo.half_size[k]
        corners = np.array([[c[0] + h[0], c[1] - h[1]], [c[0] + h[0], c[1] + h[1]],
                            [c[0] - h[0], c[1] + h[1]], [c[0] - h[0], c[1] - h[1]]])
        uv, _ = _project(np.column_stack([corners, np.full(4, geo.top_z[k])]))
        keys.append({"pitch": piano.key_to_pitch(k), "black": bool(geo.is_black[k]),
                     "polygon_px": uv.tolist()})
    return {"homography": _homography().tolist(), "image_size": [W, H], "frame_index": 0,
            "method": "override", "pitch_range": [21, 108], "keys": keys, "residual_px": 0.0,
            "confidence": 1.0, "player_side": "bottom"}


def _true_depth() -> np.ndarray:
    """(H, W) camera depth Z of the scene: black and white key tops over a floor at z = 0."""
    K, R, t = _camera()
    geo = piano.geometry()
    vv, uu = np.mgrid[0:H, 0:W].astype(float)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ R  # piano dirs
    c = CAM_CENTER
    best = np.full((H, W), np.inf)
    for sel, z in ((geo.is_black, 0.035), (~geo.is_black, WHITE_TOP), (None, 0.0)):
        lam = (z - c[2]) / rays[..., 2]
        p = c + rays * lam[..., None]
        if sel is None:
            hit = np.ones((H, W), bool)
        else:
            cc, hh = geo.center[sel], geo.half_size[sel]
            hit = ((np.abs(p[..., None, 0] - cc[:, 0]) <= hh[:, 0])
                   & (np.abs(p[..., None, 1] - cc[:, 1]) <= hh[:, 1])).any(-1)
        zc = (p - c) @ R[2]
        best = np.where(hit & (zc < best), zc, best)
    return best


PADS = np.array([[0.02, 0.10, WHITE_TOP], [0.03, 0.20, 0.045], [0.0, -0.15, 0.06],
                 [0.04, -0.30, 0.03]])


def _scene(noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A relative disparity map = affine(1 / true depth) + noise, with fingertip blobs.

    Returns (rel map, fingertip surface pixels (n, 2), their true surface heights (n,)).
    """
    Z = _true_depth()
    surface = PADS + np.array([0.0, 0.0, 2 * HALF_T])
    uv, zc = _project(surface)
    vv, uu = np.mgrid[0:H, 0:W]
    for (u, v), z in zip(uv, zc, strict=True):
        Z = np.where((uu - u) ** 2 + (vv - v) ** 2 <= 9.0, z, Z)  # a 3 px finger blob
    rng = np.random.default_rng(seed)
    rel = 2.0 / Z + 0.3 + rng.normal(0.0, noise, Z.shape)
    return rel.astype(np.float32), uv, surface[:, 2]


# -- camera ------------------------------------------------------------------------------------
def test_camera_from_homography_recovers_focal_and_centre():
    cam = camera.camera_from_homography(_homography(), (W, H), WHITE_TOP)
    assert cam is not None and cam.focal_source == "homography"
    assert cam.K[0, 0] == pytest.approx(FOCAL, rel=0.02)
    np.testing.assert_allclose(cam.center, CAM_CENTER, atol=0.01)
    assert cam.tilt_deg == pytest.approx(TILT_DEG, abs=0.5)
    # parallax: a pad pixel lifted to its true height lands on the true point
    uv, _ = _project(PADS)
    xy = camera.apply_homography(_homography(), uv)
    p = camera.lift_to_height(xy, PADS[:, 2], WHITE_TOP, cam)
    np.testing.assert_allclose(p, PADS, atol=2e-3)


def test_overhead_homography_uses_default_focal_and_mirror_has_no_camera():
    s = 0.002  # 2 mm per px, camera straight above: tilt 0, focal not observable
    Hm = np.array([[0, s, -s * H / 2], [s, 0, -s * W / 2], [0, 0, 1.0]])
    cam = camera.camera_from_homography(Hm, (W, H), WHITE_TOP)
    assert cam is not None and cam.focal_source == "default" and cam.tilt_deg < 1.0
    assert cam.center[2] > WHITE_TOP
    mirrored = Hm @ np.diag([-1.0, 1.0, 1.0])  # u flipped: no real camera sees the piano so
    assert camera.camera_from_homography(mirrored, (W, H), WHITE_TOP) is None


# -- keyboard calibration ----------------------------------------------------------------------
def test_plane_fit_recovers_key_tops_and_fingertip_heights():
    kb = _keyboard()
    rel, tip_uv, tip_z = _scene(noise=0.002)
    key_top = depth_fit.keyboard_label_map(kb, (W, H))
    occl = np.zeros((H, W), bool)
    for u, v in tip_uv:  # the fingers cover the keys under them
        occl[int(v) - 5:int(v) + 6, int(u) - 5:int(u) + 6] = True
    fit = depth_fit.fit_keyboard_plane(rel, key_top, occl, disparity=True)
    assert fit is not None and fit.residual_m < 0.003
    # recovered key-top heights, per key kind, over all visible keyboard pixels
    vv, uu = np.nonzero(np.isfinite(key_top) & ~occl)
    z_hat = fit.height(rel[vv, uu], np.column_stack([uu, vv]).astype(float))
    truth = key_top[vv, uu]
    for level in (WHITE_TOP, 0.035):
        sel = truth == np.float32(level)
        assert np.median(z_hat[sel]) == pytest.approx(level, abs=1e-3)
    # fingertip surfaces, from single noisy pixels, up to 6 cm above the floor
    z_tip = fit.height(depth_fit.sample_map(rel, tip_uv), tip_uv)
    np.testing.assert_allclose(z_tip, tip_z, atol=0.005)


def test_plane_fit_refuses_without_black_keys_or_with_wrong_sign():
    kb = _keyboard()
    rel, _, _ = _scene(noise=0.002)
    key_top = depth_fit.keyboard_label_map(kb, (W, H))
    only_white = np.where(key_top == np.float32(0.035), np.nan, key_top)
    assert depth_fit.fit_keyboard_plane(rel, only_white) is None
    # a depth (not disparity) map would have the opposite sign; told the wrong kind, refuse
    assert depth_fit.fit_keyboard_plane(rel, key_top, disparity=False) is None
    assert depth_fit.fit_keyboard_plane(-rel, key_top, disparity=False) is not None


# -- synthetic hands ----------------------------------------------------------------------------
def _hand_3d(y0: float, side: str, tip_z: np.ndarray, lift: float = 0.0) -> np.ndarray:
    """(21, 3) MediaPipe-ordered landmark centre lines of a palm-down hand, fingers toward -x.

    ``tip_z``: (5,) centre-line heights of the thumb..little tips.
    """
    s = 1.0 if side == "right" else -1.0  # the right hand's little finger is toward +y
    zk = WHITE_TOP + lifting.KNUCKLE_HEIGHT_M + lift
    P = np.zeros((21, 3))
    P[0] = [0.16, y0, zk]
    thumb_y = y0 - s * 0.035
    P[1:5] = [[0.13, thumb_y, zk], [0.10, thumb_y - s * 0.01, zk - 0.01],
              [0.075, thumb_y - s * 0.015, tip_z[0] + 0.006], [0.055, thumb_y - s * 0.015,
                                                              tip_z[0]]]
    for i, f in enumerate(range(1, 5)):
        y = y0 - s * 0.012 + s * 0.02 * i
        base = 1 + 4 * f
        P[base:base + 4] = [[0.09, y, zk], [0.06, y, zk - 0.005], [0.04, y, tip_z[f] + 0.008],
                            [0.03, y, tip_z[f]]]
    return P


def _hands_columns(n: int, present_right: np.ndarray | None = None,
                   right_tips: np.ndarray | None = None, left_tips: np.ndarray | None = None,
                   lift: float = 0.0) -> tuple[dict, list[np.ndarray]]:
    """hands.parquet columns for n frames; returns (columns, per-frame true pads (10, 3)).

    ``right_tips`` / ``left_tips``: (5,) or per-frame (n, 5) tip centre-line heights; ``lift``
    raises the true knuckles above :data:`lifting.KNUCKLE_HEIGHT_M` (negative: lower), which the
    MediaPipe-shape heights cannot see, so they come out biased by ``-lift``.
    """
    K, R, t = _camera()
    tips_r = right_tips if right_tips is not None else np.array([0.035, 0.03, 0.05, 0.04, 0.045])
    tips_l = left_tips if left_tips is not None else np.array([0.04, WHITE_TOP + HALF_T, 0.05,
                                                               0.06, 0.04])
    tips_r = np.broadcast_to(tips_r, (n, 5))
    tips_l = np.broadcast_to(tips_l, (n, 5))
    cols: dict[str, list] = {"frame_index": [], "timestamp": []}
    for sd in tables.HAND_SIDES:
        for c in ("present", "filled", "score", "landmarks_px", "landmarks_z", "world"):
            cols[f"{sd}.{c}"] = []
    truth = []
    pres_r = present_right if present_right is not None else np.ones(n, bool)
    for i in range(n):
        cols["frame_index"].append(i)
        cols["timestamp"].append(i / 30.0)
        pads = np.full((10, 3), np.nan)
        for sd, y0, tz in (("right", 0.2 + 0.002 * i, tips_r[i]), ("left", -0.2, tips_l[i])):
            P = _hand_3d(y0, sd, tz, lift=lift)
            uv, zc = _project(P)
            pc = P @ R.T + t
            present = bool(pres_r[i]) if sd == "right" else True
            cols[f"{sd}.present"].append(present)
            cols[f"{sd}.filled"].append(False)
            cols[f"{sd}.score"].append(np.float32(0.9 if present else 0.0))
            # MediaPipe's relative z: depth from the wrist in the units of u / width
            cols[f"{sd}.landmarks_z"].append(((zc - zc[0]) * FOCAL / (zc[0] * W)
                                              ).astype(np.float32))
            cols[f"{sd}.landmarks_px"].append(uv.astype(np.float32))
            cols[f"{sd}.world"].append((pc - pc.mean(0)).astype(np.float32))
            tips, dips = list(tables.FINGERTIP_LANDMARKS), [3, 7, 11, 15, 19]
            pad = P[tips] + lifting.PAD_FRACTION * (P[dips] - P[tips]) - [0, 0, HALF_T]
            pad[:, :2] = (P[tips] + lifting.CONTACT_FRACTION * (P[dips] - P[tips]))[:, :2]
            first = 0 if sd == "right" else 5
            pads[first:first + 5] = pad if present else np.nan
        truth.append(pads)
    arr = {k: np.asarray(v) for k, v in cols.items()}
    return arr, truth


def test_lift_song_plane_backend_matches_synthetic_hands():
    cols, truth = _hands_columns(6)
    pts, valid, fig = lifting.lift_song(cols, _keyboard(), (W, H))
    assert valid.all()
    err = np.abs(pts - np.stack(truth))
    assert err[..., :2].max() < 0.006  # x, y within 6 mm (pad pixel + parallax)
    assert err[..., 2].max() < 0.01  # z within 1 cm from MediaPipe's hand shape
    assert fig["camera"]["focal_source"] == "homography"
    assert fig["height_above_keys_m"]["p5"] >= -lifting.KEY_TRAVEL_M


def test_plane_constraint_clamps_below_key_travel():
    # fingertips modelled 4 cm below the key tops: impossible, clamped to top - travel
    cols, _ = _hands_columns(2, right_tips=np.full(5, WHITE_TOP - 0.04))
    pts, valid, _ = lifting.lift_song(cols, _keyboard(), (W, H))
    assert valid[:, :5].all()
    np.testing.assert_allclose(pts[:, :5, 2], WHITE_TOP - lifting.KEY_TRAVEL_M, atol=1e-6)


def _pressing_tips(n: int, phase: float) -> np.ndarray:
    """(n, 5) tip centre lines that come down onto the white key tops (pad on the top) every
    20 frames and rise up to 3 cm between, each finger at its own phase."""
    i = np.arange(n)[:, None] + 4.0 * np.arange(5)[None, :] + phase
    return WHITE_TOP + HALF_T + 0.03 * (0.5 - 0.5 * np.cos(2 * np.pi * i / 20.0))


def test_height_calibration_removes_a_known_bias():
    n, bias = 60, 0.025
    # the real knuckles sit 25 mm lower than the nominal knuckle height MediaPipe heights assume,
    # so every tracked fingertip comes out 25 mm too high
    cols, truth = _hands_columns(n, right_tips=_pressing_tips(n, 0.0),
                                 left_tips=_pressing_tips(n, 7.0), lift=-bias)
    truth = np.stack(truth)
    raw, valid_r, _ = lifting.lift_song(cols, _keyboard(), (W, H), calibrate=False)
    pts, valid, fig = lifting.lift_song(cols, _keyboard(), (W, H))
    assert valid.all() and valid_r.all()
    assert np.median(raw[..., 2] - truth[..., 2]) == pytest.approx(bias, abs=0.004)
    err = pts[..., 2] - truth[..., 2]
    assert np.abs(np.median(err, axis=0)).max() < 0.003  # the bias is gone, per finger
    assert np.abs(err).max() < 0.006
    assert np.abs(pts[..., :2] - truth[..., :2]).max() < 0.006  # parallax redone at the new z
    assert fig["height_shift_source"] == ["finger"] * 10
    np.testing.assert_allclose(fig["height_shift_m"], -bias, atol=0.003)
    assert fig["height_above_keys_m"]["p5"] < 0.003 < fig["height_above_keys_raw_m"]["p5"]


def test_height_shifts_fall_back_to_the_hand():
    n = 80
    rng = np.random.default_rng(3)
    xy = np.zeros((n, 10, 2))
    xy[..., 0] = 0.05  # on the white keys' front ends
    xy[..., 1] = np.linspace(-0.3, 0.3, 10)
    z = WHITE_TOP + 0.02 + rng.uniform(0.0, 0.03, (n, 10))
    z[:, 1] += 0.01  # the right index sits 1 cm higher still: its own shift
    ok = np.ones((n, 10), bool)
    ok[5:, 4] = False  # the right little finger is seen over the keys only 5 times: hand shift
    ok[:, 5:] = False  # the left hand is never over the keys: no shift
    xy[:, 3] = [0.5, 0.0]  # the right ring finger is off the keyboard (x past the key fronts)
    shift, source, fig = lifting.height_shifts(z, xy, ok)
    assert source[:5] == ["finger", "finger", "finger", "hand", "hand"]
    assert source[5:] == ["none"] * 5 and (shift[5:] == 0).all()
    assert shift[1] == pytest.approx(-0.03, abs=0.003)
    assert shift[0] == pytest.approx(-0.02, abs=0.003)
    assert shift[3] == shift[4] == pytest.approx(np.median(shift[[0, 1, 2]]))
    assert fig["frames_over_keys"][:5] == [n, n, n, 0, 5]
    # a black key under the finger: its top is the reference
    geo = piano.geometry()
    k = int(piano.black_key_indices()[20])
    xy_b = np.broadcast_to(geo.center[k, :2], (n, 10, 2))
    zb = np.full((n, 10), 0.035 + 0.02)
    sb, _, _ = lifting.height_shifts(zb, xy_b, np.ones((n, 10), bool))
    np.testing.assert_allclose(sb, -0.02, atol=1e-9)


def test_depth_fusion_interpolates_the_correction_within_presence_runs():
    n = 11
    pres = np.ones(n, bool)
    pres[7] = False
    cols, _ = _hands_columns(n, present_right=pres)
    plane, valid_p, _ = lifting.lift_song(cols, _keyboard(), (W, H))
    # depth says every fingertip is 1 cm higher than MediaPipe at net frames 0 and 5
    fits = {r: {"heights": plane[r, :, 2].astype(float) + 0.01, "residual_m": 0.0}
            for r in (0, 5)}
    fused, valid, fig = lifting.lift_song(cols, _keyboard(), (W, H), depth_fits=fits, stride=5)
    assert fig["depth_fused_frames"] == 2
    dz = fused[..., 2] - plane[..., 2]
    w_d = 1 / lifting._SIGMA_DEPTH_FLOOR_M ** 2
    w_m = 1 / lifting._SIGMA_MEDIAPIPE_M ** 2
    expect = 0.01 * w_d / (w_d + w_m)
    np.testing.assert_allclose(dz[:7, :5], expect, atol=1e-4)  # interpolated 1-4, held at 6
    # frames 8-10 come after the right hand's gap at 7, with no net frame in their run: no
    # correction for the right hand; the left hand (always present) holds frame 5's
    np.testing.assert_allclose(dz[8:, :5], 0.0, atol=1e-6)
    np.testing.assert_allclose(dz[:, 5:], expect, atol=1e-4)
    assert not valid[7, :5].any() and valid[7, 5:].all()


# -- Depth Anything backend, tiny random model from disk ------------------------------------
@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    pytest.importorskip("transformers")
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    d = tmp_path_factory.mktemp("tiny-depth-anything")
    bb = Dinov2Config(image_size=56, patch_size=14, hidden_size=32, num_hidden_layers=4,
                      num_attention_heads=2, intermediate_size=64,
                      out_features=["stage1", "stage2", "stage3", "stage4"],
                      reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=32,
                              neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                              head_hidden_size=8, patch_size=14)
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    with torch.no_grad():  # random init leaves the head's output ~0; make it non-trivial
        for p in model.parameters():
            p.normal_(0.0, 0.2)
    model.save_pretrained(d)
    DPTImageProcessorPil(size={"height": 56, "width": 56}, keep_aspect_ratio=True,
                         ensure_multiple_of=14, do_rescale=True, do_normalize=True,
                         image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225]
                         ).save_pretrained(d)
    return d


def test_depth_anything_offline_shapes_determinism_and_batching(tiny_weights, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    be = backends.resolve("depth-anything", tiny_weights, device="cpu", batch=3)
    assert be is not None and be.name == "depth-anything" and be.is_disparity
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (90, 160, 3), dtype=np.uint8) for _ in range(4)]
    maps = be.predict(frames)
    assert len(maps) == 4 and all(m.shape == (90, 160) and m.dtype == np.float32 for m in maps)
    assert np.isfinite(np.stack(maps)).all() and np.ptp(maps[0]) > 0
    again = be.predict(frames)
    for a, b in zip(maps, again, strict=True):
        np.testing.assert_array_equal(a, b)
    single = [be.predict([f])[0] for f in frames]
    scale = max(float(np.abs(np.stack(maps)).max()), 1e-12)
    for a, b in zip(maps, single, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4 * scale, rtol=1e-4)
    # mixed sizes in one batch are run one by one
    mixed = be.predict([frames[0], rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)])
    assert mixed[0].shape == (90, 160) and mixed[1].shape == (64, 64)
    np.testing.assert_allclose(mixed[0], single[0], atol=1e-4 * scale, rtol=1e-4)


def test_backend_resolution(tmp_path, monkeypatch, tiny_weights):
    monkeypatch.delenv(backends.WEIGHTS_ENV, raising=False)
    assert backends.resolve("auto") is None and backends.resolve("plane", tiny_weights) is None
    assert backends.resolve("auto", tiny_weights, device="cpu").name == "depth-anything"
    monkeypatch.setenv(backends.WEIGHTS_ENV, str(tiny_weights))
    assert backends.resolve("auto", device="cpu") is not None
    monkeypatch.delenv(backends.WEIGHTS_ENV)
    with pytest.raises(PandoraError, match="needs weights"):
        backends.resolve("depth-anything")
    with pytest.raises(PandoraError, match="not a transformers model directory"):
        backends.resolve("depth-anything", tmp_path / "nowhere")
    with pytest.raises(PandoraError, match="unknown"):
        backends.resolve("midas")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "config.json").write_text("{not json")
    with pytest.raises(PandoraError, match="cannot load"):
        backends.resolve("depth-anything", tmp_path / "broken", device="cpu").load()


# -- the stage end to end ----------------------------------------------------------------------
def _song_dir(tmp_path: Path, n: int = 8) -> tuple[Song, SongDir]:
    wd = SongDir.of(tmp_path / "work", "clip")
    cols, _ = _hands_columns(n)
    tables.write_table(wd.hands, cols, meta={"width": W, "height": H, "fps": 30.0})
    write_json(wd.keyboard, _keyboard())
    video = tmp_path / "clip.mp4"
    return Song(id="clip", midi="robopianist:x.mid", video=str(video)), wd


def test_stage_end_to_end_plane(tmp_path, monkeypatch):
    monkeypatch.delenv(backends.WEIGHTS_ENV, raising=False)
    song, wd = _song_dir(tmp_path)
    ctx = StageContext(song=song, wd=wd, options={})
    rep = runner.run_stage("depth", ctx)
    assert rep["status"] == "ok" and rep["backend"] == "plane" and rep["frames"] == 8
    assert rep["valid_fraction"] == 1.0 and rep["valid_per_finger"] == [8] * 10
    assert rep["plane_fit_residual_m"] is None and rep["stride"] is None
    assert len(rep["height_shift_m"]) == 10 and len(rep["height_shift_source"]) == 10
    cols, meta = tables.read_table(wd.fingertips)
    assert meta["height_shift_m"] == rep["height_shift_m"]
    assert meta["height_shift_source"] == rep["height_shift_source"]
    assert cols["fingertips"].shape == (8, 10, 3) and cols["valid"].shape == (8, 10)
    assert cols["fingertips"].dtype == np.float32 and meta["backend"] == "plane"
    np.testing.assert_array_equal(cols["frame_index"], np.arange(8))
    # right-hand fingers (0-4) at +y, left (5-9) at -y; thumbs inside the little fingers
    ft = cols["fingertips"]
    assert (ft[:, :5, 1] > 0).all() and (ft[:, 5:, 1] < 0).all()
    assert (ft[:, 0, 1] < ft[:, 4, 1]).all() and (ft[:, 5, 1] > ft[:, 9, 1]).all()
    assert runner.run_stage("depth", ctx)["skipped"]


def test_stage_does_not_apply_to_midi_only_songs():
    assert not stage.STAGE.applies(Song(id="m", midi="robopianist:x.mid"))
    assert stage.STAGE.applies(Song(id="v", midi="robopianist:x.mid", video="/v.mp4"))


def test_stage_bad_keyboard_is_one_clear_line(tmp_path, monkeypatch):
    monkeypatch.delenv(backends.WEIGHTS_ENV, raising=False)
    song, wd = _song_dir(tmp_path, n=2)
    wd.keyboard.write_text(json.dumps({"homography": [[1, 0], [0, 1]]}))
    with pytest.raises(PandoraError, match="keyboard.json: not a usable keyboard calibration"):
        runner.run_stage("depth", StageContext(song=song, wd=wd, options={}))
    assert not wd.fingertips.exists()


def test_stage_end_to_end_depth_anything(tmp_path, tiny_weights, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    song, wd = _song_dir(tmp_path, n=8)
    write_noise_video(wd.video_path("mp4"), n=8, width=W, height=H, seed=2)
    opts = {"depth.backend": "auto", "depth.weights": str(tiny_weights), "depth.stride": 3,
            "depth.batch": 2, "depth.device": "cpu"}
    steps: list[int] = []
    ctx = StageContext(song=song, wd=wd, options=opts,
                       progress=lambda d, total, adv: steps.append(adv))
    rep = runner.run_stage("depth", ctx)
    assert rep["backend"] == "depth-anything" and rep["stride"] == 3
    # frames 0, 3, 6 ran through the net; a random net cannot be calibrated to the keyboard,
    # so every fit is refused and the fingertips fall back to MediaPipe + the plane
    assert rep["plane_fit"]["frames_run"] == 3 and sum(steps) == 3
    assert rep["plane_fit"]["frames_fit"] == 0 and rep["plane_fit"]["frames_failed"] == 3
    assert rep["plane_fit_residual_m"] is None and rep["depth_fused_frames"] == 0
    assert rep["valid_fraction"] == 1.0
    assert "video" in rep["inputs"] and rep["inputs"]["params"]["value"]["stride"] == 3


@pytest.mark.skipif(not os.environ.get(backends.WEIGHTS_ENV), reason="no real depth weights")
def test_real_weights_load(monkeypatch):
    be = backends.resolve("depth-anything", device="auto")
    out = be.predict([np.zeros((120, 160, 3), np.uint8)])
    assert out[0].shape == (120, 160)
