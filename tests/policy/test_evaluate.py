"""End-to-end evaluation on a real 2-second song in RoboPianist's physics."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pandora_data.errors import PandoraError
from pandora_data.schema import ACTION_DIM
from pandora_policy.data import FeatureRange, fit_normalizer, open_shards
from pandora_policy.env import ResidualActions, SongEnv, episode_midi
from pandora_policy.evaluate import evaluate, markdown_table, rollout, rollouts
from pandora_policy.policy import DiffusionPolicy, PolicyConfig
from pandora_policy.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_fixtures import two_second_midi, write_song_shards  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def song(tmp_path_factory) -> tuple[Path, Path]:
    """(shards, midi) of the 2-second song, and a briefly trained run on it."""
    root = tmp_path_factory.mktemp("eval")
    midi = two_second_midi(root / "song.mid")
    shards = write_song_shards(root / "shards", midi)
    return shards, midi


@pytest.mark.slow
def test_eval_two_second_song_end_to_end(song, tmp_path: Path) -> None:
    shards, midi = song
    run = tmp_path / "run"
    train(TrainConfig(dataset=str(shards), out=str(run), epochs=1, batch_size=16, threads=1,
                      val_fraction=0.0),
          PolicyConfig(down_dims=(32, 64), cond_embed_dim=32, step_embed_dim=16, ddim_steps=4),
          progress=False)
    result = evaluate(run, shards, oracle="local")
    out = json.loads((run / "eval" / "eval.json").read_text())
    assert out == json.loads(json.dumps(result))
    (row,) = out["songs"]
    assert row["song"] == "two-second"
    assert row["steps"] >= 38  # 2 s at 20 Hz (plus robopianist's buffer)
    for method in ("policy", "nominal"):
        for m in ("precision", "recall", "f1", "onset_f1"):
            assert 0.0 <= row[method][m] <= 1.0
        assert set(out["mean"][method]) == {"precision", "recall", "f1", "onset_f1"}
    chunks = row["timing"]["chunks"]
    assert chunks == int(np.ceil(row["steps"] / 8))  # receding horizon, Ta = 8 of Tp = 16
    md = (run / "eval" / "eval.md").read_text()
    assert "| open-loop nominal |" in md and "| Residual DDIM policy |" in md
    assert md == markdown_table(out)
    if "rewards" in row:
        assert {"policy", "nominal"} <= set(row["rewards"])

    # The nominal rollout equals RoboPianist's own replay of the episode's nominal.
    from pandora_data.robot.env import replay

    ep = open_shards(shards).episode(0)
    ref = replay(ep["action.nominal"], midi)
    for m in ("precision", "recall", "f1", "onset_f1"):
        assert row["nominal"][m] == pytest.approx(ref.metrics[m])
    # ... and the expert row is the episode's own action replayed the same way.
    ref = replay(ep["action"], midi)
    for m in ("precision", "recall", "f1", "onset_f1"):
        assert row["expert"][m] == pytest.approx(ref.metrics[m])
    assert out["mean"]["expert_songs"] == 1 and "| Expert (demonstration) |" in md

    with pytest.raises(PandoraError, match="not in the dataset"):
        evaluate(run, shards, songs=["nope"])

    # A song with no episode: its nominal comes from the MIDI-only planner + IK retargeting.
    unseen = tmp_path / "unseen.mid"
    unseen.write_bytes(midi.read_bytes())
    planned = evaluate(run, shards, songs=["two-second", str(unseen)], out_dir=tmp_path / "ev2",
                       jobs=2)
    assert [r["song"] for r in planned["songs"]] == ["two-second", "unseen"]
    # Two processes (--jobs 2) play the dataset's song exactly as one process does.
    for method in ("policy", "nominal"):
        assert planned["songs"][0][method] == row[method]
    assert planned["songs"][1]["episode"] is None and planned["songs"][1]["steps"] >= 38
    assert planned["songs"][1]["expert"] is None and planned["mean"]["expert_songs"] == 1
    assert 0.0 <= planned["songs"][1]["nominal"]["onset_f1"] <= 1.0
    with pytest.raises(PandoraError, match="residual"):
        evaluate(run, shards, no_residual=True)

    # --n-act: re-plan every 2 steps; the nominal does not depend on it, the chunk count does.
    fast = evaluate(run, shards, out_dir=tmp_path / "ev3", n_act=2)
    (frow,) = fast["songs"]
    assert fast["n_act"] == 2 and out["n_act"] == 8
    assert frow["timing"]["chunks"] == int(np.ceil(frow["steps"] / 2))
    assert frow["nominal"] == row["nominal"]
    assert "2 of each chunk's steps executed" in markdown_table(fast)
    with pytest.raises(PandoraError, match="--n-act 16"):
        evaluate(run, shards, out_dir=tmp_path / "ev4", n_act=16)  # To - 1 + Ta > Tp

    # The default temperature 0: no noise enters the chunks, so the DDIM seed does not matter.
    assert out["temperature"] == 0.0
    other = evaluate(run, shards, out_dir=tmp_path / "seed1", seed=1)
    assert other["songs"][0]["policy"] == row["policy"]
    warm = evaluate(run, shards, out_dir=tmp_path / "warm", temperature=1.0)
    assert warm["temperature"] == 1.0 and "noise temperature 1" in markdown_table(warm)
    with pytest.raises(PandoraError, match="--temperature"):
        evaluate(run, shards, out_dir=tmp_path / "ev5", temperature=-1.0)


def test_episode_midi_and_song_env_observations(song, tmp_path: Path) -> None:
    shards, midi = song
    reader = open_shards(shards)
    path = episode_midi(reader.episode_meta(0), tmp_path)
    assert path.read_bytes() == midi.read_bytes()
    env = SongEnv(path)
    ep = reader.episode(0)
    res = rollout(env, ep["action.nominal"])
    # The env's observations are the shard's: the first state/goal match the episode's.
    obs = env.reset()
    assert np.allclose(obs["observation.state"], ep["observation.state"][0], atol=1e-5)
    assert np.array_equal(obs["observation.goal"], ep["observation.goal"][0])
    assert res.steps == env.num_steps == len(ep["action"])
    with pytest.raises(PandoraError, match="carries no MIDI"):
        episode_midi({"song_id": "x", "meta": {}}, tmp_path)


def _stub_policy(shards: Path, residual: bool, y: np.ndarray,
                 conds: list | None = None, local: bool = False) -> DiffusionPolicy:
    """A real policy whose DDIM sampler is replaced by a known normalised chunk ``y`` (Tp, A),
    with a target normaliser far from the identity (asymmetric, a different range per action);
    a residual one is conditioned on the nominal (``local``: of the predicted steps as well).
    ``conds`` collects the conditioning it gets."""
    reader = open_shards(shards)
    norm = fit_normalizer(reader, [0], residual, use_nominal=residual, local_nominal=local)
    norm.features["target"] = FeatureRange(np.full(ACTION_DIM, -0.2),
                                           np.linspace(0.1, 0.5, ACTION_DIM))
    if residual:  # the fixture's nominal is constant: give its normaliser a range
        norm.features["action.nominal"] = FeatureRange(np.full(ACTION_DIM, -1.0),
                                                       np.full(ACTION_DIM, 1.0))
    cfg = PolicyConfig(down_dims=(32, 64), cond_embed_dim=32, step_embed_dim=16, ddim_steps=2,
                       residual=residual, use_nominal=residual, local_nominal=local)
    policy = DiffusionPolicy(cfg, norm)
    known = torch.from_numpy(y)

    def sample_normalized(cond, *args, **kwargs):
        if conds is not None:
            conds.append(cond.numpy().copy())
        return known[None].expand(cond.shape[0], -1, -1).clone()

    policy.sample_normalized = sample_normalized  # type: ignore[method-assign]
    return policy


def _ramped_nominal(shards: Path, rise: float) -> tuple:
    """(reader, episode 0, its nominal plus a ramp rising by ``rise``): a nominal that changes
    every step, so that the step each chunk sees it at is checked."""
    reader = open_shards(shards)
    ep = reader.episode(0)
    ramp = np.linspace(0.0, rise, len(ep["action.nominal"]), dtype=np.float32)[:, None]
    return reader, ep, ep["action.nominal"] + ramp


@pytest.mark.parametrize("residual", [True, False])
def test_executed_action_is_nominal_plus_unnormalised_prediction(song, tmp_path: Path,
                                                                 residual: bool) -> None:
    shards, _ = song
    reader, ep, nominal = _ramped_nominal(shards, 0.05)
    cfg = PolicyConfig()
    y = np.linspace(-0.9, 0.7, cfg.n_pred * ACTION_DIM, dtype=np.float32).reshape(
        cfg.n_pred, ACTION_DIM)
    conds: list[np.ndarray] = []
    policy = _stub_policy(shards, residual, y, conds)
    env = SongEnv(episode_midi(reader.episode_meta(0), tmp_path))
    executed: list[np.ndarray] = []
    step = env.step
    env.step = lambda a: (executed.append(np.array(a, dtype=np.float64)), step(a))[1]
    res = rollout(env, nominal, policy)
    assert res.chunks == int(np.ceil(res.steps / cfg.n_act))
    pred = policy.normalizer.features["target"].unnormalize(y)  # (Tp, A) in action units
    assert not np.allclose(pred, y, atol=1e-2)  # the normaliser is no identity
    for t, a in enumerate(executed):
        want = pred[cfg.n_obs - 1 + t % cfg.n_act] + (nominal[t] if residual else 0.0)
        np.testing.assert_allclose(a, want, atol=1e-5, err_msg=f"step {t}")
    if residual:  # each chunk saw the nominal of its observed steps (t - 1, t), normalised
        norm = policy.normalizer
        for c, cond in enumerate(conds):
            t = c * cfg.n_act
            seen = cond.reshape(cfg.n_obs, norm.obs_dim)[:, -ACTION_DIM:]
            want = norm.features["action.nominal"].normalize(nominal[[max(t - 1, 0), t]])
            np.testing.assert_allclose(seen, want, atol=1e-5, err_msg=f"chunk {c}")


def test_local_nominal_conditioning_is_the_training_window_of_each_chunk(song, tmp_path: Path
                                                                          ) -> None:
    """In closed loop a chunk at step t sees the nominal of steps t-To+1 .. t-To+Tp (the last
    one repeated past the end), normalised, exactly as its training window packs it."""
    from pandora_policy.data import _Episode, _window

    shards, _ = song
    reader, ep, nominal = _ramped_nominal(shards, 0.5)
    cfg = PolicyConfig()
    conds: list[np.ndarray] = []
    policy = _stub_policy(shards, True, np.zeros((cfg.n_pred, ACTION_DIM), np.float32), conds,
                          local=True)
    env = SongEnv(episode_midi(reader.episode_meta(0), tmp_path))
    res = rollout(env, nominal, policy)
    norm, h = policy.normalizer, policy.config.horizons
    frames = {**ep, "action.nominal": nominal}
    train_ep = _Episode(norm.cond_frames(frames), norm.target_frames(frames),
                        norm.local_frames(frames))
    assert len(conds) == res.chunks > 2
    for c, cond in enumerate(conds):
        t = c * cfg.n_act
        window, _ = _window(train_ep, t, h)
        assert cond.shape == (1, policy.cond_dim) == (1, window.size)
        # The observations differ (closed loop); the local part is the plan's, known ahead.
        np.testing.assert_allclose(cond[0, policy.global_dim:], window[policy.global_dim:],
                                   atol=1e-6, err_msg=f"chunk {c}")
    last = conds[-1][0, policy.global_dim:].reshape(cfg.n_pred, ACTION_DIM)
    assert np.allclose(last[-1], norm.local_frames({"action.nominal": nominal[-1:]})[0])


def test_residual_actions_add_the_residual_to_the_nominal() -> None:
    nominal = np.arange(3 * ACTION_DIM, dtype=np.float32).reshape(3, ACTION_DIM) / 100
    out = np.full(ACTION_DIM, 0.25, dtype=np.float32)
    ra = ResidualActions(nominal, residual=True)
    np.testing.assert_allclose(ra(1, out), nominal[1] + 0.25)
    np.testing.assert_allclose(ra(7, out), nominal[2] + 0.25)  # past the end: the last nominal
    np.testing.assert_allclose(ResidualActions(None, residual=False)(0, out), out)


def test_lock_step_rollouts_equal_single_rollouts(song, tmp_path: Path) -> None:
    # Batching the DDIM calls of several rollouts changes no rollout: each has its own noise.
    shards, _ = song
    reader = open_shards(shards)
    ep = reader.episode(0)
    norm = fit_normalizer(reader, [0], True)
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=(32, 64), cond_embed_dim=32,
                                          step_embed_dim=16, ddim_steps=2), norm).eval()
    midi = episode_midi(reader.episode_meta(0), tmp_path)
    envs = [SongEnv(midi), SongEnv(midi)]
    gens = [torch.Generator().manual_seed(s) for s in (1, 2)]
    both = rollouts(envs, [ep["action.nominal"]] * 2, policy, generators=gens)
    for k, seed in enumerate((1, 2)):
        one = rollout(envs[k], ep["action.nominal"], policy, seed=seed)
        assert one.chunks == both[k].chunks
        np.testing.assert_array_equal(one.record.key_states, both[k].record.key_states)
        np.testing.assert_allclose(one.record.fingertips, both[k].record.fingertips, atol=1e-4)


def test_temperature_scales_the_initial_noise(song, tmp_path: Path) -> None:
    """Each chunk's DDIM starts from temperature x N(0, I): zeros at 0, half the spread at 0.5."""
    import dataclasses

    shards, _ = song
    reader = open_shards(shards)
    cfg = PolicyConfig()
    policy = _stub_policy(shards, True, np.zeros((cfg.n_pred, ACTION_DIM), np.float32))
    stub = policy.sample_normalized
    starts: list[torch.Tensor] = []

    def sample(cond, steps, eta, gen, x_init):
        starts.append(x_init.clone())
        return stub(cond)

    policy.sample_normalized = sample  # type: ignore[method-assign]
    env = SongEnv(episode_midi(reader.episode_meta(0), tmp_path))
    spread = {}
    for temperature in (0.0, 0.5, 1.0):
        policy.config = dataclasses.replace(policy.config, temperature=temperature)
        starts.clear()
        rollout(env, reader.episode(0)["action.nominal"], policy)
        spread[temperature] = float(torch.cat(starts).std())
    assert spread[0.0] == 0.0
    assert spread[0.5] == pytest.approx(0.5 * spread[1.0], rel=1e-5)
    assert spread[1.0] == pytest.approx(1.0, abs=0.1)
