"""Windows over shards, normalisation, the episode split, and the streaming dataset."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from pandora_data.errors import PandoraError
from pandora_policy.data import (
    FeatureRange,
    Horizons,
    Normalizer,
    StreamingWindowDataset,
    WindowDataset,
    fit_normalizer,
    open_shards,
    split_episodes,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_fixtures import write_synthetic_shards  # noqa: E402


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return write_synthetic_shards(tmp_path_factory.mktemp("data") / "shards", 3, 20)


def test_feature_range_round_trip_and_constant_dims() -> None:
    fr = FeatureRange(np.array([0.0, -2.0, 5.0]), np.array([1.0, 2.0, 5.0]))
    x = np.array([[0.0, -2.0, 5.0], [1.0, 2.0, 5.0], [0.5, 0.0, 5.0]], dtype=np.float32)
    y = fr.normalize(x)
    assert np.allclose(y[:2, :2], [[-1, -1], [1, 1]])
    assert np.allclose(y[:, 2], 0.0)  # constant dimension is centred, not blown up
    assert np.allclose(fr.unnormalize(y), x, atol=1e-6)
    back = FeatureRange.from_json(fr.to_json())
    assert np.array_equal(back.normalize(x), y)


def test_normalizer_from_stats_and_residual(shards: Path) -> None:
    reader = open_shards(shards)
    norm = fit_normalizer(reader, [0, 1], residual=True)
    assert norm.obs_dim == 52 + 11 * 89
    for i in (0, 1):
        t = norm.target_frames(reader.episode(i))
        assert t.min() >= -1 - 1e-5 and t.max() <= 1 + 1e-5  # training residuals fill [-1, 1]
    assert np.allclose(norm.features["observation.state"].lo, reader.stats["observation.state"]["min"])
    ab = fit_normalizer(reader, [0, 1], residual=False)
    assert np.allclose(ab.features["target"].hi, reader.stats["action"]["max"])
    back = Normalizer.from_json(norm.to_json())
    ep = reader.episode(2)
    assert np.array_equal(back.cond_frames(ep), norm.cond_frames(ep))
    assert back.residual and not back.use_fingertips
    with_tips = fit_normalizer(reader, [0], use_fingertips=True)
    assert with_tips.obs_dim == norm.obs_dim + 30


def test_nominal_conditioning_is_the_normalised_nominal_of_each_step(shards: Path) -> None:
    reader = open_shards(shards)
    plain = fit_normalizer(reader, [0, 1])
    nom = fit_normalizer(reader, [0, 1], use_nominal=True)
    assert nom.obs_dim == plain.obs_dim + 45
    ep = reader.episode(2)
    cond = nom.cond_frames(ep)
    assert np.array_equal(cond[:, :plain.obs_dim], plain.cond_frames(ep))
    lo = np.asarray(reader.stats["action.nominal"]["min"])
    hi = np.asarray(reader.stats["action.nominal"]["max"])
    live = hi - lo > 1e-3
    want = 2 * (ep["action.nominal"] - lo) / np.where(live, hi - lo, 1) - 1
    assert np.allclose(cond[:, plain.obs_dim:][:, live], want[:, live], atol=1e-5)
    back = Normalizer.from_json(nom.to_json())
    assert back.use_nominal and np.array_equal(back.cond_frames(ep), cond)
    old = nom.to_json()
    del old["use_nominal"]  # a checkpoint from before the option
    assert not Normalizer.from_json(old).use_nominal


def test_windows_pad_at_edges_and_align_obs_with_actions(shards: Path) -> None:
    reader = open_shards(shards)
    norm = fit_normalizer(reader, [0])
    h = Horizons(2, 16, 8)
    ds = WindowDataset(reader, [0], norm, h)
    ep = reader.episode(0)
    n = len(ep["action"])
    assert len(ds) == n
    cond = norm.cond_frames(ep)
    target = norm.target_frames(ep)
    first = ds[0]
    assert first["cond"].shape == (2 * norm.obs_dim,)
    assert first["target"].shape == (16, 45)
    # Step 0: the observation window repeats frame 0; actions start at frame 0 (index To-1).
    assert np.allclose(first["cond"].numpy(), np.concatenate([cond[0], cond[0]]))
    assert np.allclose(first["target"][1].numpy(), target[0])
    mid = ds[5]
    assert np.allclose(mid["cond"].numpy(), np.concatenate([cond[4], cond[5]]))
    assert np.allclose(mid["target"].numpy(), target[4:20])
    last = ds[n - 1]
    assert np.allclose(last["target"][-1].numpy(), target[-1])  # end padded with the last frame


def test_local_nominal_windows_carry_the_nominal_of_the_predicted_steps(shards: Path) -> None:
    reader = open_shards(shards)
    norm = fit_normalizer(reader, [0], local_nominal=True)
    plain = fit_normalizer(reader, [0])
    assert norm.obs_dim == plain.obs_dim and norm.local_dim == 45 and plain.local_dim == 0
    h = Horizons(2, 16, 8)
    ds = WindowDataset(reader, [0], norm, h)
    ep = reader.episode(0)
    n = len(ep["action"])
    local = norm.features["action.nominal"].normalize(ep["action.nominal"])
    for t in (0, 5, n - 1):
        item = ds[t]
        glob, loc = item["cond"][:2 * norm.obs_dim], item["cond"][2 * norm.obs_dim:]
        assert np.array_equal(glob.numpy(), WindowDataset(reader, [0], plain, h)[t]["cond"].numpy())
        idx = np.clip(np.arange(t - 1, t + 15), 0, n - 1)  # the target's steps
        assert np.allclose(loc.numpy().reshape(16, 45), local[idx])
    back = Normalizer.from_json(norm.to_json())
    assert back.local_nominal and back.local_dim == 45
    old = norm.to_json()
    del old["local_nominal"]  # a checkpoint from before the option
    assert not Normalizer.from_json(old).local_nominal


def test_horizons_validate() -> None:
    with pytest.raises(ValueError):
        Horizons(2, 8, 8)


def test_split_by_episode_is_disjoint_and_seeded() -> None:
    tr, va = split_episodes(10, 0.2, seed=3)
    assert len(va) == 2 and sorted(tr + va) == list(range(10))
    assert split_episodes(10, 0.2, seed=3) == (tr, va)
    assert split_episodes(1, 0.5, seed=0) == ([0], [])  # always keeps a training episode


def test_streaming_yields_the_same_windows_as_the_cache(shards: Path) -> None:
    reader = open_shards(shards)
    eps = [0, 1, 2]
    norm = fit_normalizer(reader, eps)
    h = Horizons()
    cached = WindowDataset(reader, eps, norm, h)
    lengths = [reader.episode_meta(i)["length"] for i in eps]
    stream = StreamingWindowDataset(reader, eps, norm, h, lengths, buffer_size=8)
    got = list(stream)
    assert len(got) == len(cached) == sum(lengths)

    def key(item) -> bytes:
        return item["cond"].numpy().tobytes() + item["target"].numpy().tobytes()

    assert sorted(map(key, got)) == sorted(key(cached[i]) for i in range(len(cached)))
    ranks = [list(StreamingWindowDataset(reader, eps, norm, h, lengths, r, 2)) for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == sum(lengths) // 2


def test_standardised_residual_targets_have_zero_mean_unit_std_and_a_matching_clip(
        shards: Path) -> None:
    reader = open_shards(shards)
    std = fit_normalizer(reader, [0, 1], target_scaling="standard")
    y = np.concatenate([std.target_frames(reader.episode(i)) for i in (0, 1)])
    live = y.std(0) > 1e-3  # the sustain residual is constant (0)
    assert np.allclose(y.mean(0), 0.0, atol=1e-4)
    assert np.allclose(y.std(0)[live], 1.0, atol=1e-3)
    assert std.target_clip == pytest.approx(float(np.abs(y[:, live]).max()), rel=1e-5)
    raw = (reader.episode(0)["action"] - reader.episode(0)["action.nominal"])
    assert np.allclose(std.features["target"].unnormalize(std.target_frames(reader.episode(0))),
                       raw, atol=1e-5)
    back = Normalizer.from_json(std.to_json())
    assert (back.target_scaling, back.target_clip) == ("standard", std.target_clip)
    old = fit_normalizer(reader, [0, 1]).to_json()
    del old["target_scaling"], old["target_clip"]  # a checkpoint from before the option
    legacy = Normalizer.from_json(old)
    assert (legacy.target_scaling, legacy.target_clip) == ("minmax", 1.0)
    with pytest.raises(PandoraError, match="residual"):
        fit_normalizer(reader, [0, 1], residual=False, target_scaling="standard")
    with pytest.raises(PandoraError, match="minmax, standard"):
        fit_normalizer(reader, [0, 1], target_scaling="zscore")
