"""Per-feature statistics of a dataset, streamed episode by episode (meta/stats.json).

The statistics are LeRobot's (``lerobot.datasets.compute_stats``): per element of the feature,
``mean``, ``std`` (population), ``min``, ``max``, the quantiles ``q01 q10 q50 q90 q99``, each an
array shaped like the feature, and ``count`` ``[n_frames]``. mean/std/min/max are exact over all
frames (Chan et al.'s parallel merge, float64). Quantiles are exact per episode and combined as
LeRobot's ``aggregate_stats`` combines them: the frame-count-weighted mean of the episodes'
quantiles (an approximation of the dataset quantile that needs no second pass).
"""

from __future__ import annotations

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot.datasets.compute_stats.DEFAULT_QUANTILES
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("mean", "std", "min", "max", *QUANTILE_KEYS)


class RunningStats:
    """Statistics of the named features, merged one episode at a time.

    Holds a few float64 arrays of each feature's shape, never the data itself.

    Args:
        shapes: feature name -> per-frame shape.
    """

    def __init__(self, shapes: dict[str, tuple[int, ...]]) -> None:
        self.count = dict.fromkeys(shapes, 0)
        self.mean = {n: np.zeros(s) for n, s in shapes.items()}
        self.m2 = {n: np.zeros(s) for n, s in shapes.items()}
        self.min = {n: np.full(s, np.inf) for n, s in shapes.items()}
        self.max = {n: np.full(s, -np.inf) for n, s in shapes.items()}
        self.q_sum = {n: np.zeros((len(QUANTILES), *s)) for n, s in shapes.items()}

    def update(self, columns: dict[str, np.ndarray]) -> None:
        """Adds one episode: ``columns[name]`` is ``(n_frames, *shape)``."""
        for name in self.count:
            x = np.asarray(columns[name], dtype=np.float64)
            nb = len(x)
            if nb == 0:
                continue
            bmean = x.mean(axis=0)
            bm2 = ((x - bmean) ** 2).sum(axis=0)
            na = self.count[name]
            n = na + nb
            delta = bmean - self.mean[name]
            self.mean[name] = self.mean[name] + delta * (nb / n)
            self.m2[name] = self.m2[name] + bm2 + delta**2 * (na * nb / n)
            self.min[name] = np.minimum(self.min[name], x.min(axis=0))
            self.max[name] = np.maximum(self.max[name], x.max(axis=0))
            self.q_sum[name] = self.q_sum[name] + nb * np.quantile(x, QUANTILES, axis=0)
            self.count[name] = n

    def result(self) -> dict[str, dict[str, np.ndarray | int]]:
        """name -> {mean, std, min, max, q01..q99: arrays of the feature's shape; count: int}."""
        out: dict[str, dict[str, np.ndarray | int]] = {}
        for name, n in self.count.items():
            d: dict[str, np.ndarray | int] = {
                "mean": self.mean[name],
                "std": np.sqrt(self.m2[name] / max(n, 1)),
                "min": self.min[name],
                "max": self.max[name],
            }
            q = self.q_sum[name] / max(n, 1)
            d.update({k: q[i] for i, k in enumerate(QUANTILE_KEYS)})
            d["count"] = n
            out[name] = d
        return out

    def to_json(self) -> dict[str, dict[str, list]]:
        """The meta/stats.json content (lists nested like the feature; count as ``[n]``)."""
        return {name: {**{k: s[k].tolist() for k in STAT_KEYS}, "count": [s["count"]]}
                for name, s in self.result().items()}
