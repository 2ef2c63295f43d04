"""Training: EMA, LR schedule, overfitting a tiny dataset, checkpoints, exact resume."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from pandora_data.errors import PandoraError
from pandora_policy.data import Horizons, WindowDataset, open_shards
from pandora_policy.policy import EMA, PolicyConfig, load_policy
from pandora_policy.train import TrainConfig, lr_lambda, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_fixtures import write_synthetic_shards  # noqa: E402

torch.set_num_threads(1)
_TINY = PolicyConfig(down_dims=(16, 32), cond_embed_dim=32, step_embed_dim=16)


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return write_synthetic_shards(tmp_path_factory.mktemp("train") / "shards", 2, 16)


def _cfg(shards: Path, out: Path, **kw) -> TrainConfig:
    base = dict(dataset=str(shards), out=str(out), epochs=2, batch_size=8, val_fraction=0.0,
                threads=1, log_every=1)
    return TrainConfig(**(base | kw))


def test_ema_decay_schedule_and_update() -> None:
    model = torch.nn.Linear(3, 2)
    ema = EMA(model, max_decay=0.9999, power=0.75)
    assert ema.decay(1) == 0.0  # first update copies
    assert ema.decay(10) == pytest.approx(1 - 10 ** -0.75)
    assert ema.decay(10**9) == pytest.approx(0.9999)
    assert all(ema.decay(s) <= ema.decay(s + 1) for s in range(1, 200))  # warm-up rises
    with torch.no_grad():
        model.weight.fill_(1.0)
    ema.update(model)  # decay 0: EMA becomes the model
    assert torch.allclose(ema.module.weight, model.weight)
    with torch.no_grad():
        model.weight.fill_(3.0)
    ema.update(model)  # step 2: decay = 1 - 2 ** -0.75
    d = 1 - 2**-0.75
    assert torch.allclose(ema.module.weight, torch.full_like(model.weight, d * 1 + (1 - d) * 3))
    assert not ema.module.weight.requires_grad


def test_lr_schedule_warmup_then_cosine_to_min() -> None:
    lrs = [1e-4 * lr_lambda(s, 1000, 100, 1e-4, 1e-6) for s in range(1001)]
    assert lrs[0] == pytest.approx(1e-6)
    assert lrs[99] == pytest.approx(1e-4)
    assert lrs[550] == pytest.approx((1e-4 + 1e-6) / 2, rel=1e-6)
    assert lrs[1000] == pytest.approx(1e-6)
    assert all(a >= b for a, b in zip(lrs[100:], lrs[101:], strict=False))


def _fixed_loss(policy, ds: WindowDataset) -> float:
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        # Many noise draws per window, so the figure reflects the fit, not the draw.
        losses = [float(policy.loss(batch["cond"], batch["target"], gen)) for _ in range(8)]
    return float(np.mean(losses))


@pytest.mark.slow
def test_loss_falls_when_overfitting_a_tiny_dataset(tmp_path: Path) -> None:
    """One 16-frame episode: the fixed-noise DDPM loss falls by a large factor (~5x in 400 steps)."""
    import copy

    from pandora_policy.data import fit_normalizer
    from pandora_policy.policy import DiffusionPolicy

    shards = write_synthetic_shards(tmp_path / "one", 1, 16)
    pcfg = PolicyConfig(down_dims=(64, 128), cond_embed_dim=32, step_embed_dim=16)
    cfg = _cfg(shards, tmp_path / "run", epochs=1000, batch_size=16, lr=1e-3, lr_min=1e-3,
               warmup_steps=0, max_steps=400, checkpoint_every=1000, log_every=50)
    reader = open_shards(shards)
    norm = fit_normalizer(reader, [0])
    ds = WindowDataset(reader, [0], norm, Horizons())
    torch.manual_seed(cfg.seed)
    initial = _fixed_loss(DiffusionPolicy(copy.deepcopy(pcfg), norm), ds)
    out = train(cfg, copy.deepcopy(pcfg), progress=False)
    trained = _fixed_loss(out["policy"].eval(), ds)
    assert trained < initial / 4, (initial, trained)
    log = json.loads((tmp_path / "run" / "log.json").read_text())
    assert log["steps"][-1]["loss"] < log["steps"][0]["loss"]


def test_train_writes_checkpoint_and_roundtrip_samples_identically(
    shards: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    summary = train(_cfg(shards, run, epochs=1), _TINY, progress=False)
    for name in ("model.safetensors", "config.json", "normalizer.json", "train_state.pt",
                 "log.json", "curve.png"):
        assert (run / name).is_file(), name
    keys = load_file(str(run / "model.safetensors")).keys()
    assert any(k.startswith("ema.") for k in keys) and any(k.startswith("model.") for k in keys)
    log = json.loads((run / "log.json").read_text())
    assert log["steps"] and log["epochs"][0]["train_loss"] > 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["policy"]["down_dims"] == [16, 32] and cfg["train"]["batch_size"] == 8

    loaded = load_policy(run, use_ema=False)
    live = summary["policy"].eval()
    cond = torch.randn(2, live.cond_dim, generator=torch.Generator().manual_seed(3))
    a = live.sample_normalized(cond, generator=torch.Generator().manual_seed(1))
    b = loaded.sample_normalized(cond, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    ema = load_policy(run, use_ema=True)
    c = ema.sample_normalized(cond, generator=torch.Generator().manual_seed(1))
    assert c.shape == a.shape and not torch.equal(a, c)  # EMA weights differ from the raw ones


def test_resume_continues_exactly(shards: Path, tmp_path: Path) -> None:
    straight = train(_cfg(shards, tmp_path / "a", epochs=3), _TINY, progress=False)

    def interrupt(step: int, loss: float) -> None:
        if step == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(_cfg(shards, tmp_path / "b", epochs=3), _TINY, progress=False, on_step=interrupt)
    st = torch.load(tmp_path / "b" / "train_state.pt", weights_only=True)
    assert st["step"] == 7 and st["batch_in_epoch"] == 2  # stopped mid-epoch (5 batches each)
    resumed = train(_cfg(shards, tmp_path / "b", epochs=3), resume=True, progress=False)
    assert resumed["steps"] == straight["steps"]
    sa, sb = straight["policy"].state_dict(), resumed["policy"].state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    ea = load_file(str(tmp_path / "a" / "model.safetensors"))
    eb = load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(torch.equal(ea[k], eb[k]) for k in ea)


def test_resume_without_state_is_a_user_error(shards: Path, tmp_path: Path) -> None:
    with pytest.raises(PandoraError, match="--resume"):
        train(_cfg(shards, tmp_path / "none"), resume=True, progress=False)
