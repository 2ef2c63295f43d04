"""Training windows over PANDORA shards, and the per-feature normaliser.

A window at step ``t`` of an episode holds the observation horizon ``To`` (steps t-To+1 .. t) as
the flattened conditioning and the prediction horizon ``Tp`` (steps t-To+1 .. t-To+Tp) of targets,
as in Diffusion Policy; indices outside the episode repeat its first / last frame. The policy
executes ``Ta`` of the ``Tp`` predicted actions, starting at the current step (index To-1).

Conditioning per step = ``observation.state`` + ``observation.goal`` (current step + lookahead)
[+ ``observation.fingertips``]. The target is the residual ``action - action.nominal`` or, for the
ablation, the absolute ``action``. Every feature is mapped to [-1, 1] from its min/max: state,
fingertips and absolute actions from ``meta/stats.json``; the goal from its known 0/1 range (so keys
unseen in training still register); residuals from a pass over the training episodes (stats.json
has no residual statistics).

Episodes come from a song-level split of the dataset (:func:`training_episodes`; ``all`` by
default), a seeded share of them held out for the validation loss.

Small datasets are cached in memory (:class:`WindowDataset`); larger ones stream episode by episode
through a shuffle buffer (:class:`StreamingWindowDataset`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from pandora_data.dataset.splits import ALL as ALL_SPLITS
from pandora_data.errors import PandoraError
from pandora_data.schema import ACTION_DIM, GOAL_DIM, N_STEPS_LOOKAHEAD, STATE_DIM

STATE = "observation.state"
GOAL = "observation.goal"
FINGERTIPS = "observation.fingertips"
ACTION = "action"
NOMINAL = "action.nominal"
TARGET = "target"  # normaliser entry of the denoised quantity (residual or absolute action).

_RANGE_EPS = 1e-4  # below this min-max range a dimension is treated as constant.
_GOAL_RANGE = (0.0, 1.0)  # goal piano roll entries are on/off.
DEFAULT_CACHE_FRAMES = 200_000  # above this many training frames, stream instead of caching.
_SHUFFLE_BUFFER = 4096  # windows held by the streaming dataset's shuffle buffer.
MINMAX = "minmax"
STANDARD = "standard"
TARGET_SCALINGS = (MINMAX, STANDARD)


def open_shards(root: str | Path) -> Any:
    """Opens a shard store with :class:`pandora_data.dataset.ShardReader`, user errors if bad."""
    from pandora_data.dataset import ShardReader

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise PandoraError(f"{root}: not a PANDORA shard store (no meta/info.json); build one with "
                           "`pandora-data build`")
    return ShardReader(root)


@dataclass
class FeatureRange:
    """Min-max normalisation of one feature to [-1, 1], element-wise."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, dtype=np.float32)
        self.hi = np.asarray(self.hi, dtype=np.float32)
        rng = self.hi - self.lo
        const = rng < _RANGE_EPS
        # Constant dimensions are centred, not scaled (avoids dividing by ~0).
        self.scale = np.where(const, 1.0, 2.0 / np.where(const, 1.0, rng)).astype(np.float32)
        self.offset = np.where(const, -(self.lo + self.hi) / 2, -1.0 - self.lo * self.scale)
        self.offset = self.offset.astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return (x * self.scale + self.offset).astype(np.float32)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return ((y - self.offset) / self.scale).astype(np.float32)

    def torch_unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        scale = torch.as_tensor(self.scale, device=y.device)
        offset = torch.as_tensor(self.offset, device=y.device)
        return (y - offset) / scale

    def to_json(self) -> dict:
        return {"min": self.lo.tolist(), "max": self.hi.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> FeatureRange:
        return cls(np.array(d["min"], dtype=np.float32), np.array(d["max"], dtype=np.float32))


@dataclass
class Normalizer:
    """Per-feature min-max normalisers (saved as ``normalizer.json`` in checkpoints).

    Attributes:
        features: name -> range; names are schema features plus ``"target"``.
        residual: whether ``"target"`` is ``action - action.nominal``.
        use_fingertips: whether the conditioning includes ``observation.fingertips``.
        use_nominal: whether the conditioning includes ``action.nominal`` (the IK plan's action
            of the step, which the residual corrects).
        local_nominal: whether the denoiser also sees ``action.nominal`` of every step of the
            prediction window, step by step beside the chunk it denoises (:attr:`local_dim`
            channels; appended to the flattened conditioning, see :func:`pack_local`).
        target_scaling: ``"minmax"`` maps the residual's training range to [-1, 1];
            ``"standard"`` maps its mean and standard deviation to 0 and unit scale per
            dimension (the ``"target"`` range is then mean -+ std), so that the data's scale
            matches the unit noise of the diffusion schedule.
        target_clip: bound of normalised targets (1 for min-max; the largest standardised
            training value for ``"standard"``): DDIM clips its x0 estimates to it.
    """

    features: dict[str, FeatureRange]
    residual: bool = True
    use_fingertips: bool = False
    use_nominal: bool = False
    local_nominal: bool = False
    target_scaling: str = MINMAX
    target_clip: float = 1.0

    @property
    def obs_dim(self) -> int:
        """Conditioning size per observation step."""
        n = STATE_DIM + (N_STEPS_LOOKAHEAD + 1) * GOAL_DIM
        n += self.features[FINGERTIPS].lo.size if self.use_fingertips else 0
        return n + (ACTION_DIM if self.use_nominal else 0)

    @property
    def local_dim(self) -> int:
        """Channels per predicted step of the local conditioning (0: none)."""
        return ACTION_DIM if self.local_nominal else 0

    def local_frames(self, frames: dict[str, np.ndarray]) -> np.ndarray | None:
        """Normalised per-step local conditioning (N, local_dim), or None without it."""
        if not self.local_nominal:
            return None
        return self.features[NOMINAL].normalize(frames[NOMINAL]).astype(np.float32)

    def cond_frames(self, frames: dict[str, np.ndarray]) -> np.ndarray:
        """Normalised per-step conditioning (N, obs_dim) from per-frame features (N, ...)."""
        parts = [
            self.features[STATE].normalize(frames[STATE]).reshape(len(frames[STATE]), -1),
            self.features[GOAL].normalize(frames[GOAL]).reshape(len(frames[GOAL]), -1),
        ]
        if self.use_fingertips:
            ft = frames[FINGERTIPS]
            parts.append(self.features[FINGERTIPS].normalize(ft).reshape(len(ft), -1))
        if self.use_nominal:
            nom = frames[NOMINAL]
            parts.append(self.features[NOMINAL].normalize(nom).reshape(len(nom), -1))
        return np.concatenate(parts, axis=1).astype(np.float32)

    def target_frames(self, frames: dict[str, np.ndarray]) -> np.ndarray:
        """Normalised per-step targets (N, action_dim)."""
        return self.features[TARGET].normalize(raw_target(frames, self.residual))

    def to_json(self) -> dict:
        return {
            "residual": self.residual,
            "use_fingertips": self.use_fingertips,
            "use_nominal": self.use_nominal,
            "local_nominal": self.local_nominal,
            "target_scaling": self.target_scaling,
            "target_clip": self.target_clip,
            "features": {k: v.to_json() for k, v in self.features.items()},
        }

    @classmethod
    def from_json(cls, d: dict) -> Normalizer:
        feats = {k: FeatureRange.from_json(v) for k, v in d["features"].items()}
        # Checkpoints from before the nominal conditioning have no "use_nominal".
        return cls(feats, bool(d["residual"]), bool(d["use_fingertips"]),
                   bool(d.get("use_nominal", False)), bool(d.get("local_nominal", False)),
                   str(d.get("target_scaling", MINMAX)), float(d.get("target_clip", 1.0)))

    def save(self, path: str | Path) -> None:
        from pandora_data.workdir import write_json

        write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        return cls.from_json(json.loads(Path(path).read_text()))


def raw_target(frames: dict[str, np.ndarray], residual: bool) -> np.ndarray:
    """The un-normalised denoising target (N, action_dim)."""
    if residual:
        return (frames[ACTION] - frames[NOMINAL]).astype(np.float32)
    return frames[ACTION].astype(np.float32)


def _stats_range(stats: dict, name: str) -> FeatureRange:
    if name not in stats:
        raise PandoraError(f"meta/stats.json has no statistics for {name!r}; rebuild the shards")
    return FeatureRange(np.asarray(stats[name]["min"]), np.asarray(stats[name]["max"]))


def _standard_range(targets: Sequence[np.ndarray]) -> tuple[FeatureRange, float]:
    """The ``"target"`` range mean -+ std of ``targets`` (N_i, A) and the largest standardised
    value (the sampler's clip), constant dimensions left out of the clip."""
    y = np.concatenate(targets).astype(np.float64)
    mean, std = y.mean(0), y.std(0)
    rng = FeatureRange(mean - std, mean + std)
    z = np.abs(rng.normalize(y.astype(np.float32)))
    varying = 2 * std >= _RANGE_EPS
    clip = float(z[:, varying].max()) if varying.any() else 1.0
    return rng, max(clip, 1.0)


def fit_normalizer(
    reader: Any, episodes: Sequence[int], residual: bool = True, use_fingertips: bool = False,
    use_nominal: bool = False, local_nominal: bool = False, target_scaling: str = MINMAX,
) -> Normalizer:
    """Builds the normaliser from the shard stats (and the training episodes for residuals)."""
    if target_scaling not in TARGET_SCALINGS:
        raise PandoraError(f"target scaling {target_scaling!r}: use one of "
                           f"{', '.join(TARGET_SCALINGS)}")
    if target_scaling == STANDARD and not residual:
        raise PandoraError("standardised targets are for residual policies; absolute actions "
                           "keep their min-max range (drop --target-scaling or --no-residual)")
    stats = reader.stats
    feats = {
        STATE: _stats_range(stats, STATE),
        GOAL: FeatureRange(
            np.full((N_STEPS_LOOKAHEAD + 1, GOAL_DIM), _GOAL_RANGE[0]),
            np.full((N_STEPS_LOOKAHEAD + 1, GOAL_DIM), _GOAL_RANGE[1]),
        ),
    }
    if use_fingertips:
        feats[FINGERTIPS] = _stats_range(stats, FINGERTIPS)
    if use_nominal or local_nominal:
        feats[NOMINAL] = _stats_range(stats, NOMINAL)
    clip = 1.0
    if residual and target_scaling == STANDARD:
        feats[TARGET], clip = _standard_range([raw_target(reader.episode(i), True)
                                               for i in episodes])
    elif residual:
        lo = np.full(ACTION_DIM, np.inf, dtype=np.float64)
        hi = np.full(ACTION_DIM, -np.inf, dtype=np.float64)
        for i in episodes:
            r = raw_target(reader.episode(i), True)
            lo, hi = np.minimum(lo, r.min(0)), np.maximum(hi, r.max(0))
        feats[TARGET] = FeatureRange(lo, hi)
    else:
        feats[TARGET] = _stats_range(stats, ACTION)
    return Normalizer(feats, residual, use_fingertips, use_nominal, local_nominal, target_scaling,
                      clip)


def split_episodes(
    num_episodes: int, val_fraction: float, seed: int
) -> tuple[list[int], list[int]]:
    """Seeded train/validation split by episode; (train, val), each sorted."""
    if num_episodes < 1:
        raise PandoraError("the shard store holds no episodes")
    n_val = int(math.floor(num_episodes * val_fraction))
    n_val = min(n_val, num_episodes - 1)  # always keep one training episode
    perm = np.random.default_rng(seed).permutation(num_episodes)
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def split_pool(reader: Any, split: str = ALL_SPLITS) -> list[int]:
    """Episode indices of a dataset split (``train``, ``val``, ``test``; ``all``: every one)."""
    return reader.split_episodes(split)


def first_songs(reader: Any, episodes: list[int], max_songs: int) -> list[int]:
    """The episodes of the first ``max_songs`` songs among ``episodes``, ranked by
    :func:`~pandora_data.dataset.splits.song_hash`: nested (the first 5 songs are among the first
    15) and independent of the manifest order, for learning curves over the number of songs."""
    from pandora_data.dataset.splits import song_hash

    ids = reader.song_ids()
    ranked = sorted({ids[i] for i in episodes}, key=song_hash)[:max_songs]
    keep = set(ranked)
    return [i for i in episodes if ids[i] in keep]


def training_episodes(
    reader: Any, split: str, val_fraction: float, seed: int, max_songs: int | None = None
) -> tuple[list[int], list[int]]:
    """(train, val) episode indices: the episodes of ``split`` (of its first ``max_songs`` songs,
    :func:`first_songs`, where given), a seeded ``val_fraction`` of them held out for the
    validation loss (:func:`split_episodes`)."""
    pool = split_pool(reader, split)
    if max_songs is not None:
        pool = first_songs(reader, pool, max_songs)
    train, val = split_episodes(len(pool), val_fraction, seed)
    return [pool[i] for i in train], [pool[i] for i in val]


@dataclass
class Horizons:
    """Observation (To), prediction (Tp) and executed action (Ta) horizons, in control steps."""

    n_obs: int = 2
    n_pred: int = 16
    n_act: int = 8

    def __post_init__(self) -> None:
        if self.n_obs < 1 or self.n_pred < 1 or self.n_act < 1:
            raise ValueError("horizons must be positive")
        if self.n_obs - 1 + self.n_act > self.n_pred:
            raise ValueError(
                f"To-1+Ta = {self.n_obs - 1 + self.n_act} exceeds the prediction horizon "
                f"Tp = {self.n_pred}"
            )

    def obs_index(self, t: int, n: int) -> np.ndarray:
        """Frame indices of the observation window ending at step ``t`` (clipped to 0..n-1)."""
        return np.clip(np.arange(t - self.n_obs + 1, t + 1), 0, n - 1)

    def pred_index(self, t: int, n: int) -> np.ndarray:
        """Frame indices of the prediction window for current step ``t`` (clipped)."""
        start = t - self.n_obs + 1
        return np.clip(np.arange(start, start + self.n_pred), 0, n - 1)


def pack_local(cond: np.ndarray, local: np.ndarray | None) -> np.ndarray:
    """The flattened conditioning of one window: the observation window's ``cond`` (To*obs_dim,)
    followed by the local conditioning of its prediction window (Tp, local_dim), flattened.

    Packing both into one vector keeps every consumer of conditioning vectors (training,
    fine-tuning's chunk buffer, the diagnostics) unchanged; the policy splits it again.
    """
    if local is None:
        return cond.astype(np.float32)
    return np.concatenate([cond.reshape(-1), local.reshape(-1)]).astype(np.float32)


@dataclass
class _Episode:
    cond: np.ndarray  # (N, obs_dim)
    target: np.ndarray  # (N, action_dim)
    local: np.ndarray | None = None  # (N, local_dim)


def _window(ep: _Episode, t: int, h: Horizons) -> tuple[np.ndarray, np.ndarray]:
    n = len(ep.cond)
    pred = h.pred_index(t, n)
    local = None if ep.local is None else ep.local[pred]
    return pack_local(ep.cond[h.obs_index(t, n)].reshape(-1), local), ep.target[pred]


def _load_episode(reader: Any, i: int, norm: Normalizer) -> _Episode:
    frames = reader.episode(i)
    return _Episode(norm.cond_frames(frames), norm.target_frames(frames), norm.local_frames(frames))


class WindowDataset(Dataset):
    """All windows of the given episodes, cached in memory (normalised, float32).

    Items are dicts with ``cond`` (To*obs_dim,) and ``target`` (Tp, action_dim) tensors.
    """

    def __init__(
        self, reader: Any, episodes: Sequence[int], norm: Normalizer, horizons: Horizons
    ) -> None:
        self.horizons = horizons
        self._episodes = [_load_episode(reader, i, norm) for i in episodes]
        self._index = [
            (e, t) for e, ep in enumerate(self._episodes) for t in range(len(ep.cond))
        ]

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        e, t = self._index[k]
        cond, target = _window(self._episodes[e], t, self.horizons)
        return {"cond": torch.from_numpy(cond), "target": torch.from_numpy(target)}


@dataclass
class StreamingWindowDataset(IterableDataset):
    """Windows streamed episode by episode through a shuffle buffer (for large datasets).

    Episodes are shuffled per epoch and dealt round-robin to (rank, dataloader worker); each rank
    yields exactly ``windows_per_rank`` windows (cycling its episodes if needed) so that DDP ranks
    run the same number of steps.
    """

    reader: Any
    episodes: Sequence[int]
    norm: Normalizer
    horizons: Horizons
    frames_per_episode: Sequence[int]
    rank: int = 0
    world_size: int = 1
    seed: int = 0
    buffer_size: int = _SHUFFLE_BUFFER
    epoch: int = field(default=0)

    def __post_init__(self) -> None:
        total = int(sum(self.frames_per_episode))
        self.windows_per_rank = total // self.world_size

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.windows_per_rank

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, wid])
        order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.episodes))
        shard = self.rank * nw + wid
        mine = [self.episodes[j] for j in order[shard :: self.world_size * nw]] or [
            self.episodes[order[shard % len(order)]]
        ]
        quota = self.windows_per_rank // nw + (wid < self.windows_per_rank % nw)
        buf: list[tuple[np.ndarray, np.ndarray]] = []
        emitted = 0
        cycle = 0
        while emitted < quota:
            ep = _load_episode(self.reader, mine[cycle % len(mine)], self.norm)
            cycle += 1
            for t in range(len(ep.cond)):
                buf.append(_window(ep, t, self.horizons))
                if len(buf) >= self.buffer_size:
                    j = int(rng.integers(len(buf)))
                    buf[j], buf[-1] = buf[-1], buf[j]
                    cond, target = buf.pop()
                    yield {"cond": torch.from_numpy(cond), "target": torch.from_numpy(target)}
                    emitted += 1
                    if emitted >= quota:
                        return
            if emitted + len(buf) >= quota:
                break
        rng.shuffle(buf)  # type: ignore[arg-type]
        for cond, target in buf[: quota - emitted]:
            yield {"cond": torch.from_numpy(cond), "target": torch.from_numpy(target)}
