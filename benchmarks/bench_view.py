"""Size and time of a song's Rerun recording (`pandora-data view --save`), against the raw-library
way of showing its video: every decoded frame logged as a JPEG image (rr.Image(...).compress, the
previous viewer's approach), on the same video.

Prints the recording's bytes (total, and its video asset) against the source video, and the
JPEG-frames reference's bytes; ratio = JPEG frames / video asset. Needs a built work dir:

    .venv/bin/pandora-data build manifests/fixtures.toml --song overhead-t13 -w /tmp/w --out /tmp/s
    .venv/bin/python benchmarks/bench_view.py manifests/fixtures.toml --song overhead-t13 -w /tmp/w
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

_JPEG_QUALITY = 80  # the previous viewer's setting


def _jpeg_frames(video: Path, out: Path) -> tuple[int, float]:
    """Logs every frame of ``video`` as a JPEG into ``out``; returns (bytes, seconds)."""
    import rerun as rr

    from pandora_data.vision.frames import iter_frames

    t0 = time.perf_counter()
    rec = rr.RecordingStream("bench_view_jpeg")
    rec.set_sinks(rr.FileSink(str(out)))
    for frame, t, rgb in iter_frames(video):
        rec.set_time("video_time", duration=t)
        rec.set_time("frame", sequence=frame)
        rec.log("video/frame", rr.Image(rgb, color_model="RGB").compress(
            jpeg_quality=_JPEG_QUALITY))
    rec.flush()
    rec.disconnect()
    return out.stat().st_size, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("target", help="manifest (.toml)")
    ap.add_argument("--song", required=True)
    ap.add_argument("-w", "--workdir", type=Path, required=True)
    args = ap.parse_args()

    from pandora_data import manifest, viz
    from pandora_data.workdir import SongDir

    song = next(s for s in manifest.load_any(args.target, None) if s.id == args.song)
    wd = SongDir.of(args.workdir, song.id)
    source = wd.video()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "song.rrd"
        t0 = time.perf_counter()
        counts = viz.log_song(song, wd, save=out, log=lambda _: None)
        ours_s = time.perf_counter() - t0
        ours = out.stat().st_size
        jpeg, jpeg_s = _jpeg_frames(source, Path(tmp) / "jpeg.rrd") if source else (0, 0.0)
    src = source.stat().st_size if source else 0
    print(f"{song.id}: {counts['steps']} steps, {counts.get('video_frames', 0)} frames")
    print(f"recording {ours / 1e6:.2f} MB in {ours_s:.1f} s; source video {src / 1e6:.2f} MB; "
          f"bound 2 x source + 5 MB = {(2 * src + 5e6) / 1e6:.2f} MB")
    if source:
        asset = counts["video_bytes"]
        print(f"video: asset {asset / 1e6:.2f} MB vs every frame as JPEG q{_JPEG_QUALITY} "
              f"{jpeg / 1e6:.2f} MB ({jpeg_s:.1f} s); ratio {jpeg / asset:.1f}x")


if __name__ == "__main__":
    main()
