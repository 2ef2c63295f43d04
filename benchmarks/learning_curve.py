"""Learning curve: per-step F1 on unseen songs against the number of training songs.

For each N of ``--songs``, trains ``pandora train --split train --max-songs N`` (the train split's
first N songs by the id hash, so every smaller set is inside every larger one) with one fixed
schedule, then evaluates it with ``pandora eval --split test`` (songs no run has seen) and on its
own first training songs (seen). Prints, and writes as ``curve.md`` / ``curve.json`` in
``--runs``, one row per N: the mean RoboPianist per-step P/R/F1 and note-onset F1 of the policy,
of the IK nominal it corrects and of the expert demonstrations, on unseen and on seen songs.

    .venv/bin/python benchmarks/learning_curve.py --dataset /work/corpus/shards \\
        --runs runs/curve --songs 5,15,50 [--max-steps 3000] [--seen 5] [-j 2] \\
        [--train-args "--local-nominal"]

A run whose ``eval/eval.json`` exists is not trained or evaluated again (delete it to redo).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
_BIN = Path(sys.executable).parent
_METHODS = ("policy", "nominal", "expert")
_METRICS = ("precision", "recall", "f1", "onset_f1")
# The schedule of every run: the demo's CPU schedule (README), a fixed number of optimiser steps
# so that runs on more songs are not also trained longer.
_TRAIN_ARGS = ("--batch-size", "32", "--down-dims", "64,128,256", "--lr", "1e-3",
               "--epochs", "1000", "--val-fraction", "0.0")


def _run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})


def _seen_songs(dataset: Path, n_train: int, n_seen: int) -> list[str]:
    sys.path.insert(0, str(_ROOT))
    from pandora_policy.data import first_songs, open_shards

    r = open_shards(dataset)
    eps = first_songs(r, r.split_episodes("train"), min(n_train, n_seen))
    ids = r.song_ids()
    return [ids[i] for i in eps]


def _means(result: dict) -> dict:
    return {m: result["mean"].get(m) for m in _METHODS}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True, help="folder for the runs and the table")
    ap.add_argument("--songs", default="5,15,50", help="training-set sizes (comma-separated)")
    ap.add_argument("--max-steps", type=int, default=3000, help="optimiser steps of every run")
    ap.add_argument("--seen", type=int, default=5, help="training songs also evaluated (seen)")
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("--train-args", default="",
                    help="further `pandora train` options of every run, e.g. '--local-nominal'")
    args = ap.parse_args()
    rows = []
    for n in (int(x) for x in args.songs.split(",")):
        run = args.runs / f"songs-{n}"
        test_json, seen_json = run / "eval" / "eval.json", run / "eval-seen" / "eval.json"
        t0 = time.perf_counter()
        if not (run / "train_state.pt").exists():
            _run([str(_BIN / "pandora"), "train", "--dataset", str(args.dataset), "--out", str(run),
                  "--split", "train", "--max-songs", str(n), "--max-steps", str(args.max_steps),
                  "--no-progress", *_TRAIN_ARGS, *args.train_args.split()])
        train_s = time.perf_counter() - t0
        if not test_json.exists():
            _run([str(_BIN / "pandora"), "eval", "--checkpoint", str(run), "--dataset",
                  str(args.dataset), "--split", "test", "--oracle", "none", "-j", str(args.jobs)])
        if not seen_json.exists():
            seen = _seen_songs(args.dataset, n, args.seen)
            _run([str(_BIN / "pandora"), "eval", "--checkpoint", str(run), "--dataset",
                  str(args.dataset), "--songs", ",".join(seen), "--oracle", "none",
                  "-j", str(args.jobs), "--out", str(run / "eval-seen")])
        test, seen = json.loads(test_json.read_text()), json.loads(seen_json.read_text())
        rows.append({"train_songs": n, "train_s": round(train_s, 1),
                     "unseen_songs": len(test["songs"]), "unseen": _means(test),
                     "seen_songs": len(seen["songs"]), "seen": _means(seen)})
    args.runs.mkdir(parents=True, exist_ok=True)
    (args.runs / "curve.json").write_text(json.dumps(rows, indent=2) + "\n")
    md = _table(rows, args.max_steps)
    (args.runs / "curve.md").write_text(md)
    print(md)


def _table(rows: list[dict], max_steps: int) -> str:
    def cell(d: dict | None) -> str:
        return "-" if not d else f"{d['f1']:.3f} / {d['onset_f1']:.3f}"

    lines = [f"Per-step F1 / onset F1 (means); every run {max_steps} optimiser steps.", "",
             "| train songs | unseen: policy | unseen: IK nominal | unseen: expert "
             "| seen: policy | seen: IK nominal | seen: expert |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        u, s = r["unseen"], r["seen"]
        lines.append(f"| {r['train_songs']} | " + " | ".join(
            cell(d.get(m)) for d in (u, s) for m in _METHODS) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
