"""Shard store throughput against raw pyarrow on the same frames.

Writes synthetic episodes with :func:`pandora_data.shards.write_dataset` (which adds per-element
streaming stats, validation of each episode and size-capped files), reads them back episode by
episode with :class:`ShardReader`, and validates them; prints frames/s and the ratio against
plain ``pq.write_table`` / ``pq.read_table`` of one table holding the same rows, same codec.

Usage: .venv/bin/python benchmarks/bench_shards.py [--episodes 10] [--frames 600]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pandora_data import schema, shards
from pandora_data.schema import EpisodeMeta

_MAX_FILE_BYTES = 16 << 20  # small enough that the run spans several data files


def _episode(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    ep = schema.empty_episode(n)
    for name in schema.DATA_FEATURES:
        f = schema.FEATURES[name]
        ep[name] = rng.standard_normal((n, *f.shape)).astype(f.dtype)
    # Goal and fingering are sparse 0/1 in real data; keep them so, so compression is realistic.
    ep["observation.goal"] = (ep["observation.goal"] > 1.5).astype(np.float32)
    ep["observation.fingering"] = (ep["observation.fingering"] > 1.0).astype(np.float32)
    return ep


def _raw_table(eps: list[dict[str, np.ndarray]]) -> pa.Table:
    cols = {}
    for name in schema.EPISODE_COLUMNS:
        arr = np.concatenate([e[name] for e in eps])
        flat = arr.reshape(len(arr), -1)
        cols[name] = (pa.array(arr) if arr.ndim == 1 else
                      pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1]))
    return pa.table(cols)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--frames", type=int, default=600)
    args = ap.parse_args()
    eps = [_episode(args.frames, i) for i in range(args.episodes)]
    n = args.episodes * args.frames
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        # Warm-up: lazy imports and first-call costs are not part of either rate.
        shards.validate(shards.write_dataset([(_episode(8, 0), EpisodeMeta("w"))],
                                             tmp / "warm")["path"])
        pq.write_table(_raw_table([_episode(8, 0)]), tmp / "warm.parquet")
        t0 = time.perf_counter()
        summary = shards.write_dataset(
            ((e, EpisodeMeta(song_id=f"s{i}")) for i, e in enumerate(eps)), tmp / "ds",
            max_file_bytes=_MAX_FILE_BYTES)
        t_write = time.perf_counter() - t0

        table = _raw_table(eps)
        t0 = time.perf_counter()
        pq.write_table(table, tmp / "raw.parquet", compression="zstd", compression_level=3,
                       use_dictionary=False)
        t_raw_write = time.perf_counter() - t0

        r = shards.ShardReader(tmp / "ds")
        t0 = time.perf_counter()
        frames = sum(len(e["index"]) for e in r.iter_episodes())
        t_read = time.perf_counter() - t0
        assert frames == n
        t0 = time.perf_counter()
        pq.read_table(tmp / "raw.parquet").combine_chunks()
        t_raw_read = time.perf_counter() - t0

        t0 = time.perf_counter()
        problems = shards.validate(tmp / "ds")
        t_val = time.perf_counter() - t0
        assert problems == [], problems

    mb = summary["data_bytes"] / (1 << 20)
    print(f"{n} frames in {args.episodes} episodes, {len(summary['data_files'])} data files, "
          f"{mb:.1f} MiB")
    print(f"write    {n / t_write:10.0f} frames/s  raw pq.write_table {n / t_raw_write:10.0f}  "
          f"ratio {t_raw_write / t_write:.2f}")
    print(f"read     {n / t_read:10.0f} frames/s  raw pq.read_table  {n / t_raw_read:10.0f}  "
          f"ratio {t_raw_read / t_read:.2f}")
    print(f"validate {n / t_val:10.0f} frames/s  (full re-read + stats recompute)")


if __name__ == "__main__":
    main()
