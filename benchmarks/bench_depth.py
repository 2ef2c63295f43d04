"""Depth stage speed: the stage's depth-net pass against the raw model rate on the same frames.

Prints frames/s of (a) the raw ``DepthAnythingBackend.predict`` on decoded frames, (b) the stage's
:func:`pandora_data.vision.lifting.depth_heights` (decode + net + keyboard fit per frame), their
ratio, and (c) the weight-free lifting (:func:`pandora_data.vision.lifting.lift_song`) rate. The
keyboard and hands are the synthetic scene of ``tests/data/test_depth.py``; the frames are noise
(the keyboard fit then fails on them, as it would on a wrong calibration, but it still runs).
Uses real weights from ``$PANDORA_DEPTH_WEIGHTS`` when set, else a tiny random Depth Anything
(the ratio then mostly measures the stage's own overhead).

    .venv/bin/python benchmarks/bench_depth.py [--frames 60] [--batch 4] [--device auto]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

# The synthetic scene lives with the tests; the repository root makes ``tests`` importable from a
# clean clone (``python benchmarks/bench_depth.py`` puts only benchmarks/ on the path).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _tiny_weights(d: Path) -> Path:
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    bb = Dinov2Config(image_size=518, patch_size=14, hidden_size=64, num_hidden_layers=4,
                      num_attention_heads=2, intermediate_size=128,
                      out_features=["stage1", "stage2", "stage3", "stage4"],
                      reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=64,
                              neck_hidden_sizes=[16, 32, 64, 64], fusion_hidden_size=32)
    torch.manual_seed(0)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(d)
    DPTImageProcessorPil(size={"height": 518, "width": 518}, keep_aspect_ratio=True,
                         ensure_multiple_of=14, do_rescale=True, do_normalize=True,
                         image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225]
                         ).save_pretrained(d)
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--device", default="auto")
    a = ap.parse_args()

    from pandora_data.vision import depth as backends
    from pandora_data.vision import lifting
    from pandora_data.vision.frames import iter_frames
    from tests.conftest import write_noise_video
    from tests.data import test_depth as scene  # the tests' synthetic keyboard and hands

    tmp = Path(tempfile.mkdtemp())
    weights = os.environ.get(backends.WEIGHTS_ENV) or str(_tiny_weights(tmp / "tiny"))
    be = backends.resolve("depth-anything", weights, device=a.device, batch=a.batch).load()
    video = tmp / "clip.mp4"
    write_noise_video(video, a.frames, scene.W, scene.H)
    hands, _ = scene._hands_columns(a.frames)
    kb = scene._keyboard()
    size = (scene.W, scene.H)
    frames = [f for _, _, f in iter_frames(video)]
    be.predict(frames[: a.batch])  # warm-up (allocations, kernels)

    t0 = time.perf_counter()
    be.predict(frames)
    raw = len(frames) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    fits, fig = lifting.depth_heights(be, video, hands, kb, size, stride=1)
    staged = len(frames) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    reps = 20
    for _ in range(reps):
        lifting.lift_song(hands, kb, size, fits or None)
    lift = reps * len(frames) / (time.perf_counter() - t0)
    print(f"weights: {'real ' + weights if os.environ.get(backends.WEIGHTS_ENV) else 'tiny random'}"
          f", device {be.device}, batch {a.batch}, {len(frames)} frames {size[0]}x{size[1]}")
    print(f"raw predict        {raw:8.2f} frames/s")
    print(f"stage depth pass   {staged:8.2f} frames/s   ratio {staged / raw:.3f}")
    print(f"lift (no net)      {lift:8.0f} frames/s")
    print(f"keyboard fits: {fig['plane_fit']}")


if __name__ == "__main__":
    main()
