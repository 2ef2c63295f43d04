"""Retarget benchmark: stage seconds per second of music, IK frames/s, replay steps/s vs bare env.

Runs fetch + align (the MIDI-only planner's demonstrations) and then the retarget stage on
robopianist's two bundled songs and prints, per song, the
corrected expert's and the nominal's replay metrics, the IK error, and the speeds, plus the bare
RoboPianist env's steps/s on the same song (zero actions) as the ratio's reference. The stage's
own speed is given as CPU seconds of the stage per second of music (<= 1: real time on one
core; CPU time, so that other load on a shared machine does not count) and as episode steps per
stage CPU second against the bare env's step rate.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_retarget.py [--passes N]
        [--workdir W --song S ...]

``--workdir`` benchmarks songs of an existing work dir instead (e.g. a real clip built with
``pandora-data build manifests/fixtures.toml``): their align outputs are copied to a scratch
folder and only the retarget stage runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pandora_data.manifest import Song  # noqa: E402
from pandora_data.robot.env import make_env  # noqa: E402
from pandora_data.runner import StageContext, run_songs  # noqa: E402
from pandora_data.schema import CONTROL_TIMESTEP_S  # noqa: E402
from pandora_data.stages import retarget  # noqa: E402
from pandora_data.workdir import SongDir  # noqa: E402

_SONGS = ("twinkle-twinkle-trimmed", "nocturne-trimmed")


def _bare_env_rate(midi: Path) -> float:
    env = make_env(midi)
    ts = env.reset()
    zero = np.zeros(env.action_spec().shape)
    n, t0 = 0, time.perf_counter()
    while not ts.last():
        ts = env.step(zero)
        n += 1
    return n / (time.perf_counter() - t0)


def _ik_rates(targets: np.ndarray, clear: np.ndarray, frames: int = 200) -> tuple[float, float]:
    """frames/s of HandsIK (with the stage's clearance mask) and of the mink reference."""
    from pandora_data.robot.ik import HandsIK, MinkHandsIK

    tg = targets[:frames].astype(np.float64)
    rates = []
    for ik, kw in ((HandsIK(), {"clear": clear[:frames]}), (MinkHandsIK(), {})):
        t0 = time.perf_counter()
        ik.solve_trajectory(tg, **kw)
        rates.append(len(tg) / (time.perf_counter() - t0))
    return rates[0], rates[1]


def copy_aligned(workdir: Path, ids: list[str], tmp: Path) -> list[Song]:
    """Copies the align outputs of songs ``ids`` of ``workdir`` into ``tmp``."""
    import shutil

    songs = []
    for name in ids:
        src, dst = SongDir.of(workdir, name), SongDir.of(tmp, name)
        dst.root.mkdir(parents=True, exist_ok=True)
        for path in (src.trajectory, src.aligned_midi):
            shutil.copy2(path, dst.root / path.name)
        songs.append(Song(id=name, midi=str(dst.aligned_midi)))
    return songs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--passes", type=int, default=None, help="correction passes (default: the stage's)")
    ap.add_argument("--workdir", type=Path, default=None, help="existing work dir with aligned songs")
    ap.add_argument("--song", action="append", default=None, help="song id in --workdir (repeat)")
    args = ap.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.workdir is None:
            songs = [Song(id=name, midi=f"robopianist:rousseau/{name}.mid") for name in _SONGS]
            run_songs(songs, tmp, ["fetch", "align"], show_progress=False)
        else:
            songs = copy_aligned(args.workdir, args.song or [], Path(tmp))
        for song in songs:
            name = song.id
            wd = SongDir.of(tmp, name)
            aligned = wd.aligned_midi
            ctx = StageContext(song=song, wd=wd,
                               options={} if args.passes is None else
                               {"retarget.correction_passes": args.passes},
                               log=lambda m: None)
            t0, c0 = time.perf_counter(), time.process_time()
            rep = retarget.run(ctx)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            bare = _bare_env_rate(aligned)
            out[name] = {**rep, "stage_s": wall, "stage_cpu_s": cpu, "bare_env_steps_per_s": bare}
            tm = rep["timings"]
            music_s = rep["frames"] * CONTROL_TIMESTEP_S
            print(f"{name}: {rep['frames']} frames ({music_s:.1f} s of music), stage {wall:.1f} s "
                  f"wall, {cpu:.1f} s CPU = {cpu / music_s:.2f} CPU s per s of music "
                  f"({music_s / cpu:.2f}x real time per core); {rep['frames'] / cpu:.1f} episode "
                  f"steps per stage CPU s vs bare env {bare:.0f} steps/s (ratio "
                  f"{rep['frames'] / cpu / bare:.3f})")
            print(f"  timings {json.dumps(rep['timings'])}")
            print(f"  expert  replay {json.dumps(rep['replay'])}")
            print(f"  nominal replay {json.dumps(rep['nominal_replay'])}")
            print(f"  IK error mm {rep['ik_error_mm']}, iterations/frame "
                  f"{rep['ik_iterations_per_frame']}, passes {rep['correction_passes']} "
                  f"(best {rep['best_pass']})")
            from pandora_data import tables

            extra, _ = tables.read_table(retarget.extra_path(ctx))
            traj, _ = tables.read_table(wd.trajectory)
            clear = np.asarray(traj["key_of_finger"])[:len(extra["targets"])] < 0
            fast, ref = _ik_rates(extra["targets"], clear)
            print(f"  IK alone on 200 expert frames: HandsIK {fast:.0f} frames/s vs mink "
                  f"reference {ref:.0f} (ratio {fast / ref:.1f})")
            print(f"  IK {tm['ik_frames_per_s']} frames/s/core (goal >= 1000); replay "
                  f"{tm['replay_steps_per_s']} steps/s vs bare env {bare:.0f} steps/s "
                  f"(ratio {tm['replay_steps_per_s'] / bare:.2f})")
    print(json.dumps({k: {"replay": v["replay"], "nominal_replay": v["nominal_replay"],
                          "stage_cpu_s_per_music_s": round(v["stage_cpu_s"] / (
                              v["frames"] * CONTROL_TIMESTEP_S), 3)}
                      for k, v in out.items()}))


if __name__ == "__main__":
    main()
