"""Reward-weighted fine-tuning end to end on a tiny policy and a real 2-second song."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pandora_data.errors import PandoraError
from pandora_policy.finetune import RESULT_FILE, chunk_weights, run
from pandora_policy.policy import load_policy
from pandora_policy.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_fixtures import two_second_midi, write_song_shards  # noqa: E402

torch.set_num_threads(1)


def test_chunk_weights_normalised_and_ordered():
    r = np.array([[0.0, 1.0, 0.5], [0.1, 0.0, 0.5]])
    w = chunk_weights(r, beta=0.1)
    np.testing.assert_allclose(w.mean(axis=0), 1.0)
    assert w[1, 0] > w[0, 0] and w[0, 1] > w[1, 1]
    np.testing.assert_allclose(w[:, 2], 1.0)  # equal rewards: equal weights
    soft = np.exp([0.0, 1.0]) / np.exp([0.0, 1.0]).sum()
    np.testing.assert_allclose(w[:, 0] / w[:, 0].sum(), soft)
    assert np.isfinite(chunk_weights(r * 1e4, beta=0.01)).all()  # no overflow
    with pytest.raises(ValueError):
        chunk_weights(r, 0.0)


@pytest.mark.slow
def test_finetune_end_to_end(tmp_path: Path) -> None:
    midi = two_second_midi(tmp_path / "song.mid")
    shards = write_song_shards(tmp_path / "shards", midi)
    run_dir = tmp_path / "run"
    train(TrainConfig(dataset=str(shards), out=str(run_dir), epochs=1, batch_size=16, threads=1,
                      val_fraction=0.0),
          pcfg_tiny(), progress=False)
    messages: list[str] = []
    out = tmp_path / "ft"
    result = run(run_dir, shards, out, oracle="local", iterations=1, rollouts_per_iter=2,
                 beta=0.05, ddim_steps=3, eta=1.0, device="cpu", grad_steps=2, lr=1e-3,
                 log=messages.append)
    saved = json.loads((out / RESULT_FILE).read_text())
    assert saved == json.loads(json.dumps(result))
    for k in ("f1_before", "f1_after", "reward_before", "reward_after"):
        assert np.isfinite(result[k])
    assert 0.0 <= result["f1_before"] <= 1.0 and 0.0 <= result["f1_after"] <= 1.0
    assert result["oracle"] == "local"
    (song,) = result["songs"]
    assert song["song"] == "two-second" and song["before"]["oracle"] == "local"
    (it,) = result["iterations_log"]
    assert it["chunks"] % 2 == 0 and it["chunks"] >= 2 * 5  # 2 rollouts x >= 40 steps / Ta 8
    assert np.isfinite(it["loss"])
    assert any("after: F1" in m for m in messages)
    # The new run dir is a loadable checkpoint whose weights moved.
    before = load_policy(run_dir, use_ema=False)
    after = load_policy(out, use_ema=False)
    diffs = [float((a - b).abs().max()) for a, b in zip(after.state_dict().values(),
                                                       before.state_dict().values(), strict=True)
             if a.dtype.is_floating_point]
    assert max(diffs) > 0
    assert load_policy(out).config == before.config

    # The "no LLM" ablation and the argument checks.
    none = run(run_dir, shards, tmp_path / "ft-none", oracle="none", iterations=0,
               ddim_steps=3, device="cpu", log=None)
    assert none["oracle"] == "none" and none["songs"][0]["before"]["oracle"] == "none"
    with pytest.raises(PandoraError, match="eta"):
        run(run_dir, shards, tmp_path / "x", eta=0.0, log=None)
    with pytest.raises(PandoraError, match="oracle"):
        run(run_dir, shards, tmp_path / "x", oracle="gpt", log=None)


def pcfg_tiny():
    from pandora_policy.policy import PolicyConfig

    return PolicyConfig(down_dims=(32, 64), cond_embed_dim=32, step_embed_dim=16, ddim_steps=4)


def test_exploration_rollouts_sample_from_unit_noise(monkeypatch) -> None:
    """The reward-weighted rollouts sample the policy's distribution (temperature 1) even when the
    checkpoint evaluates from zero noise, and the policy's own setting is restored afterwards."""
    import types

    from pandora_policy import finetune

    seen = []

    def fake_rollout(env, nominal, policy, *args, on_chunk=None, **kwargs):
        seen.append(policy.config.temperature)
        on_chunk(torch.zeros(1, 3), np.zeros((16, 45), np.float32))
        return types.SimpleNamespace(record="record")

    monkeypatch.setattr(finetune, "rollout", fake_rollout)
    from pandora_policy.policy import PolicyConfig

    policy = types.SimpleNamespace(config=PolicyConfig(temperature=0.0))
    rec, conds, chunks = finetune._sample_rollout(None, None, policy, None, 4, 1.0,
                                                  torch.Generator())
    assert seen == [1.0] and rec == "record" and conds.shape == (1, 3)
    assert policy.config.temperature == 0.0
