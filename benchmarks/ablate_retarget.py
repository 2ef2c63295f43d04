"""Retarget option ablation: the retarget stage of aligned songs under stage options, side by side.

Copies the align outputs of ``--song``s of an existing work dir (e.g. ``pandora-data align
manifests/demo.toml -w W``) into a scratch folder per variant, runs only the retarget stage with
each variant's options, two songs at a time, and prints per song and on average the corrected
expert's RoboPianist per-step F1, note-onset F1, key-down coverage and wrong onsets, the stage's
CPU seconds per second of music, and the nominal's (the plan open loop) figures; ``plan_lost``
and ``physics_lost`` split the goal's key-down time the expert misses into what its plan did not
command and what the physics did not follow (the report's ``coverage_causes``). Single
closed-loop passes (``--set retarget.correction_passes=0 --set retarget.held_plan=false``) make a
cheap, deterministic proxy on MIDI-only songs.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/ablate_retarget.py --workdir W \\
        --song nocturne --song twinkle-twinkle --set retarget.correction_passes=0 \\
        --variant off:retarget.lookahead_hold_down=false --variant on: [--jobs 2] [--json out.json]

Every ``--set`` applies to every variant; a ``--variant NAME:FIELD=VALUE,FIELD=VALUE`` adds its own
(``NAME:`` alone: the shared options only).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pandora_data.config import check_options, parse_assignments  # noqa: E402

_FIGURES = ("f1", "onset_f1", "coverage", "plan_lost", "physics_lost", "wrong",
            "cpu_s_per_music_s", "nominal_f1", "nominal_onset_f1", "nominal_coverage")


def _one(job: tuple[str, str, str, dict]) -> tuple[str, str, dict]:
    """Runs the retarget stage of one song of ``workdir`` in ``scratch`` with ``options``."""
    from bench_retarget import copy_aligned

    from pandora_data.metrics import lost_to
    from pandora_data.runner import StageContext
    from pandora_data.schema import CONTROL_TIMESTEP_S
    from pandora_data.stages import retarget
    from pandora_data.workdir import SongDir

    workdir, scratch, name, options = job
    (song,) = copy_aligned(Path(workdir), [name], Path(scratch))
    ctx = StageContext(song=song, wd=SongDir.of(scratch, name), options=options,
                       log=lambda m: None)
    c0 = time.process_time()
    rep = retarget.run(ctx)
    cpu = time.process_time() - c0
    r, nom = rep["replay"], rep["nominal_replay"]
    plan_lost, physics_lost = lost_to(rep["coverage_causes"]["replay"])
    return scratch, name, {"f1": r["f1"], "onset_f1": r["onset_f1"], "coverage": r["coverage"],
                           # the goal's key-down time the plan did not command / the physics
                           # did not follow (metrics.COVERAGE_CAUSES)
                           "plan_lost": plan_lost, "physics_lost": physics_lost,
                           "wrong": rep["onsets_wrong"],
                           "cpu_s_per_music_s": cpu / (rep["frames"] * CONTROL_TIMESTEP_S),
                           "nominal_f1": nom["f1"], "nominal_onset_f1": nom["onset_f1"],
                           "nominal_coverage": nom["coverage"],
                           "kept": f"{rep['plan']} pass {rep['best_pass']}",
                           "passes": rep["passes"]}


def _variant(text: str) -> tuple[str, dict]:
    name, _, sets = text.partition(":")
    return name, parse_assignments(s for s in sets.split(",") if s)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workdir", type=Path, required=True, help="work dir with aligned songs")
    ap.add_argument("--song", action="append", required=True, help="song id (repeat)")
    ap.add_argument("--set", action="append", default=[], help="STAGE.FIELD=VALUE for all")
    ap.add_argument("--variant", action="append", default=None,
                    help="NAME:STAGE.FIELD=VALUE,... (repeat; default: one, the shared options)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args()
    shared = parse_assignments(args.set)
    variants = [_variant(v) for v in (args.variant or ["default:"])]
    for name, opts in variants:
        check_options({**shared, **opts}, where=f"variant {name}")
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(args.jobs) as pool:
        scratch = {name: str(Path(tmp) / name) for name, _ in variants}
        jobs = [(str(args.workdir), scratch[name], song, {**shared, **opts})
                for name, opts in variants for song in args.song]
        by_dir = {v: k for k, v in scratch.items()}
        for where, song, figs in pool.map(_one, jobs):
            out.setdefault(by_dir[where], {})[song] = figs
            print(f"{by_dir[where]:>12s} {song}: " + ", ".join(
                f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in figs.items()
                if k != "passes"), flush=True)
    print(f"\n{'variant':>12s} " + " ".join(f"{k:>17s}" for k in _FIGURES))
    for name, _ in variants:
        songs = out[name].values()
        means = {k: sum(s[k] for s in songs) / len(songs) for k in _FIGURES}
        out[name]["mean"] = means
        print(f"{name:>12s} " + " ".join(f"{means[k]:17.3f}" for k in _FIGURES))
    if args.json:
        args.json.write_text(json.dumps({"shared": shared, "variants": dict(variants),
                                         "figures": out}, indent=1))


if __name__ == "__main__":
    main()
