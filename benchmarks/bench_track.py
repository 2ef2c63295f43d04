"""track stage frames/s against the raw MediaPipe ``detect_for_video`` rate, and --jobs scaling.

Both sides decode the same frames with PyAV and feed them to a HandLandmarker (VIDEO mode, two
hands); the raw loop does nothing else, the stage also labels, fills, smooths and writes Parquet.
Model loading is outside the raw timing and inside the stage's (it is part of the stage's cost).

    .venv/bin/python benchmarks/bench_track.py [--video PATH] [--jobs 1 2] [--repeat 2]

Prints frames/s of each and the ratio stage/raw (goal >= 0.9), then the stage's frames/s per
``track.jobs`` value and the speed-up over one job.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

_DEFAULT_VIDEO = (Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "piano"
                  / "overhead_flipped_v10.wmv")
_MS_PER_S = 1000.0


def raw_rate(video: Path, model: Path) -> tuple[int, float, float]:
    """(frames, frames/s of decode+detect, frames/s of detect alone) of the bare library loop."""
    from pandora_data.vision.frames import iter_frames
    from pandora_data.vision.landmarker import create_landmarker, to_mp_image

    lm = create_landmarker(model)
    n = 0
    detect_s = 0.0
    last_ms = -1
    t0 = time.perf_counter()
    try:
        for _i, t, rgb in iter_frames(video):
            ms = max(int(round(t * _MS_PER_S)), last_ms + 1)
            last_ms = ms
            image = to_mp_image(rgb)
            t1 = time.perf_counter()
            lm.detect_for_video(image, ms)
            detect_s += time.perf_counter() - t1
            n += 1
    finally:
        lm.close()
    wall = time.perf_counter() - t0
    return n, n / wall, n / detect_s


def stage_rate(video: Path, model: Path, jobs: int) -> tuple[int, float, dict]:
    """(frames, frames/s over the whole stage run, report) of the track stage."""
    from pandora_data.manifest import Song
    from pandora_data.runner import StageContext
    from pandora_data.stages import track
    from pandora_data.workdir import SongDir

    with tempfile.TemporaryDirectory(prefix="bench-track-") as tmp:
        wd = SongDir(Path(tmp) / "song")
        dest = wd.video_path(video.suffix)
        dest.parent.mkdir(parents=True)
        shutil.copyfile(video, dest)
        song = Song(id="bench", midi="robopianist:rousseau/twinkle-twinkle-trimmed.mid",
                    video=str(video))
        ctx = StageContext(song=song, wd=wd, options={"track.model": str(model),
                                                      "track.jobs": jobs}, log=lambda m: None)
        t0 = time.perf_counter()
        rep = track.run(ctx)
        wall = time.perf_counter() - t0
    return rep["frames"], rep["frames"] / wall, rep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", type=Path, default=None,
                    help=f"a piano video with hands (default: {_DEFAULT_VIDEO.name} of the shared "
                         "fixtures)")
    ap.add_argument("--model", type=Path, default=None, help="a .task (default: provisioned)")
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=2, help="best of N interleaved runs")
    args = ap.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from pandora_data.vision import models

    if args.video is None:
        if not _DEFAULT_VIDEO.exists():
            # A clean clone has no fixtures (tests that need them skip too); the stage needs a
            # video with hands, which cannot be synthesised, so the benchmark says so and passes.
            print(f"skipped: {_DEFAULT_VIDEO.resolve()} not found (the shared fixtures); "
                  "pass --video PATH")
            return
        args.video = _DEFAULT_VIDEO
    if not args.video.exists():
        raise SystemExit(f"{args.video}: not found; pass --video PATH")
    model = models.provision(task=args.model, log=lambda m: None).path
    print(f"video {args.video.name}, model {model}, cpus {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.1f}")

    # Interleaved repeats, best of each: on a shared machine the load drifts between runs.
    raws: list[tuple[int, float, float]] = []
    stages: dict[int, list[tuple[int, float, dict]]] = {j: [] for j in args.jobs}
    for _ in range(args.repeat):
        raws.append(raw_rate(args.video, model))
        for jobs in args.jobs:
            stages[jobs].append(stage_rate(args.video, model, jobs))
    raw = max(raws, key=lambda r: r[1])
    print(f"raw detect_for_video loop: {raw[0]} frames, {raw[1]:.1f} frames/s with decode, "
          f"{raw[2]:.1f} frames/s detect alone (best of {args.repeat})")
    by_jobs: dict[int, float] = {}
    for jobs, runs in stages.items():
        n, fps, rep = max(runs, key=lambda r: r[1])
        by_jobs[jobs] = fps
        two = rep["frames_with_hands"]["2"] / n
        print(f"stage track.jobs={jobs}: {n} frames, {fps:.1f} frames/s "
              f"(two hands in {two:.1%}, best of {args.repeat})")
    if 1 in by_jobs:
        print(f"ratio stage/raw (jobs=1): {by_jobs[1] / raw[1]:.3f}  (goal >= 0.9)")
        for jobs, fps in by_jobs.items():
            if jobs != 1:
                print(f"scaling jobs={jobs} vs 1: x{fps / by_jobs[1]:.2f}")


if __name__ == "__main__":
    main()
