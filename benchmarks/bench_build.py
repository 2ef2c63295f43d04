"""Dataset build throughput at scale: seconds of music built per wall second per core, peak RSS.

Runs every stage for every song of a manifest through :func:`pandora_data.runner.run_songs` (the
code behind ``pandora-data build``: the local process pool or Ray), writes the shards and
validates them; a background thread samples the resident memory of this process and all its
descendants (the pool or Ray's workers) every :data:`_SAMPLE_S`. Prints one line per figure:
songs ok / failed, seconds of music (episode lengths), wall seconds, music s per wall s per core
and against real time, peak RSS of the whole process tree and of its largest process.

A rerun skips the finished songs (skip-by-hash), so ``--workdir`` makes an interrupted build
resume; ``--force`` measures from scratch.

Usage::

    .venv/bin/python benchmarks/bench_build.py manifests/bach.toml --limit 100 -j 2 \\
        --workdir /tmp/bach-work --out /tmp/bach-shards [--executor ray] \\
        [--option retarget.correction_passes=0 --option retarget.lookahead=false]
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from pathlib import Path

import psutil

from pandora_data import manifest, runner, shards
from pandora_data.schema import CONTROL_TIMESTEP_S
from pandora_data.tables import read_table
from pandora_data.workdir import SongDir

_SAMPLE_S = 0.5  # memory sampling period
_STATUS_S = 60.0  # a status line this often (elapsed, episodes written, peak RSS so far)
_MIB = float(1 << 20)


class _PeakRss:
    """Samples the RSS of this process and its descendants until stopped; every
    :data:`_STATUS_S` prints how many of ``episodes`` exist (so a long build shows progress)."""

    def __init__(self, episodes: list[Path]) -> None:
        self.episodes = episodes
        self.tree_peak = 0
        self.process_peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        t0 = last = time.perf_counter()
        while not self._stop.is_set():
            if time.perf_counter() - last >= _STATUS_S:
                last = time.perf_counter()
                done = sum(p.is_file() for p in self.episodes)
                print(f"[{last - t0:.0f} s] {done}/{len(self.episodes)} episodes, peak RSS "
                      f"{self.tree_peak / _MIB:.0f} MiB", flush=True)
            total, biggest = 0, 0
            for p in [me, *me.children(recursive=True)]:
                try:
                    rss = p.memory_info().rss
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    continue
                total += rss
                biggest = max(biggest, rss)
            self.tree_peak = max(self.tree_peak, total)
            self.process_peak = max(self.process_peak, biggest)
            self._stop.wait(_SAMPLE_S)

    def __enter__(self) -> _PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _option(kv: str) -> tuple[str, object]:
    key, _, value = kv.partition("=")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("manifest", type=Path)
    ap.add_argument("--limit", type=int, default=None, help="first N songs of the manifest")
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("--executor", default="local", choices=("local", "ray"))
    ap.add_argument("--workdir", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="shard folder to write")
    ap.add_argument("--option", action="append", default=[], type=_option,
                    help="stage option KEY=VALUE (JSON value), e.g. retarget.correction_passes=0")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()

    songs = manifest.load(args.manifest)[: args.limit]
    options = dict(args.option)
    cores = args.jobs if args.executor == "local" else (os.cpu_count() or 1)
    t0 = time.perf_counter()
    episodes = [SongDir.of(args.workdir, s.id).episode for s in songs]
    with _PeakRss(episodes) as rss:
        results = runner.run_songs(songs, args.workdir, list(runner.STAGE_ORDER),
                                   options=options, force=args.force, jobs=args.jobs,
                                   executor=args.executor, show_progress=False)
        built_s = time.perf_counter() - t0
        ok = [s for s, r in zip(songs, results, strict=True) if r.ok]
        summary = shards.build_from_workdir(ok, args.workdir, args.out) if ok else {}
        problems = shards.validate(args.out) if ok else ["no song built"]
    wall = time.perf_counter() - t0
    # Only songs this run retargeted count (a resumed run skips the finished ones).
    fresh = [s for s, r in zip(songs, results, strict=True)
             if r.ok and not r.reports.get("retarget", {}).get("skipped")]
    music_s = sum(len(read_table(SongDir.of(args.workdir, s.id).episode)[0]["action"])
                  for s in fresh) * CONTROL_TIMESTEP_S
    for r in results:
        if not r.ok:
            print(f"FAILED {r.song}: {r.error}")
    print(f"songs: {len(ok)} ok ({len(fresh)} built now, the rest skipped as finished), "
          f"{len(results) - len(ok)} failed of {len(songs)}; "
          f"executor {args.executor}, jobs {args.jobs}, options {json.dumps(options)}")
    print(f"music built now: {music_s:.1f} s; wall: {wall:.1f} s (stages {built_s:.1f} s, shards "
          f"{wall - built_s:.1f} s); shards {'valid' if not problems else problems[:3]}")
    print(f"throughput: {music_s / wall:.3f} s of music per wall s, "
          f"{music_s / wall / cores:.3f} per core ({cores} cores)")
    print(f"peak RSS: {rss.tree_peak / _MIB:.0f} MiB (process tree), "
          f"{rss.process_peak / _MIB:.0f} MiB (largest process)")
    print(json.dumps({"summary": summary}, default=str)[:400])


if __name__ == "__main__":
    main()
