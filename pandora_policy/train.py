"""Training loop: DDPM loss, AdamW, cosine LR with warm-up, EMA, checkpoints, resume and DDP.

A run directory ``runs/NAME`` holds the latest checkpoint (``model.safetensors`` with model and EMA
weights, ``config.json``, ``normalizer.json``), ``train_state.pt`` (optimiser, LR schedule, RNG
and position, for ``--resume``), ``log.json`` and ``curve.png``.

Under ``torchrun`` (``WORLD_SIZE`` > 1) the same entry point trains data-parallel: each process
takes ``LOCAL_RANK``'s device, wraps the policy in DistributedDataParallel (gloo on CPU, nccl on
CUDA), reads its share of windows through a DistributedSampler, and only rank 0 writes files.

Reproducibility: the sampler order depends on (seed, epoch) only and the diffusion noise comes from
a dedicated generator whose state is checkpointed, so a resumed run continues exactly where the
interrupted one stopped (mid-epoch included).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from pandora_data import interrupts
from pandora_data.errors import PandoraError
from pandora_data.workdir import atomic_path, write_json

from .data import (
    DEFAULT_CACHE_FRAMES,
    StreamingWindowDataset,
    WindowDataset,
    fit_normalizer,
    open_shards,
    training_episodes,
)
from .policy import CONFIG_FILE, EMA, DiffusionPolicy, PolicyConfig, save_policy

STATE_FILE = "train_state.pt"
LOG_FILE = "log.json"
CURVE_FILE = "curve.png"
_NOISE_SEED_STRIDE = 1_000_003  # separates the per-rank noise streams.
_VAL_SEED = 12345  # fixed noise for comparable validation losses across epochs.
_WARMUP_FRACTION_CAP = 0.1  # warm-up never exceeds this share of a (short) schedule.


@dataclass
class TrainConfig:
    """Optimisation settings (saved in ``config.json``'s ``train`` section)."""

    dataset: str = ""
    out: str = ""
    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-4
    lr_min: float = 1e-6
    warmup_steps: int = 500
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    grad_clip: float = 1.0
    ema_decay: float = 0.9999
    ema_power: float = 0.75
    seed: int = 0
    device: str = "auto"
    max_steps: int | None = None
    val_fraction: float = 0.1
    split: str = "all"  # dataset split to train on (train, val, test; all: every episode)
    max_songs: int | None = None  # only the split's first N songs (data.first_songs)
    cache_frames: int = DEFAULT_CACHE_FRAMES
    num_workers: int = 0
    threads: int | None = None  # torch CPU threads (None: torch's default)
    log_every: int = 10
    checkpoint_every: int = 1  # epochs


@dataclass
class _Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _dist_from_env() -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    return _Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` -> CUDA (this process's local rank) when available, else CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise PandoraError("--device cuda: no CUDA device is available; use --device cpu")
        return torch.device("cuda", local_rank)
    try:
        return torch.device(name)
    except RuntimeError as e:
        raise PandoraError(f"--device {name!r}: {e}") from None


def lr_lambda(step: int, total: int, warmup: int, lr: float, lr_min: float) -> float:
    """LR multiplier: linear warm-up, then cosine from ``lr`` to ``lr_min`` at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return (lr_min + (lr - lr_min) * 0.5 * (1 + math.cos(math.pi * progress))) / lr


def _episode_length(reader: Any, i: int) -> int:
    meta = reader.episode_meta(i)
    for key in ("length", "num_frames", "n_frames"):
        v = meta.get(key) if isinstance(meta, dict) else getattr(meta, key, None)
        if v is not None:
            return int(v)
    return len(reader.episode(i)["action"])


def _make_loader(reader, episodes, norm, cfg: TrainConfig, pcfg: PolicyConfig, d: _Dist):
    lengths = [_episode_length(reader, i) for i in episodes]
    if sum(lengths) <= cfg.cache_frames:
        ds = WindowDataset(reader, episodes, norm, pcfg.horizons)
        sampler = DistributedSampler(
            ds, num_replicas=d.world_size, rank=d.rank, shuffle=True, seed=cfg.seed,
            drop_last=d.enabled,
        )
        loader = DataLoader(ds, cfg.batch_size, sampler=sampler, num_workers=cfg.num_workers)
        return loader, sampler, len(sampler)
    ds = StreamingWindowDataset(
        reader, episodes, norm, pcfg.horizons, lengths, d.rank, d.world_size, cfg.seed
    )
    loader = DataLoader(ds, cfg.batch_size, num_workers=cfg.num_workers)
    return loader, ds, len(ds)


def _save_curve(log: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    if log["steps"]:
        ax.plot([r["step"] for r in log["steps"]], [r["loss"] for r in log["steps"]],
                label="train loss", lw=1)
    val = [r for r in log["epochs"] if r.get("val_loss") is not None]
    if val:
        ax.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", label="val (EMA)")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("denoising MSE")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


@torch.no_grad()
def _val_loss(model: DiffusionPolicy, loader: DataLoader | None, device: torch.device) -> float | None:
    if loader is None:
        return None
    gen = torch.Generator().manual_seed(_VAL_SEED)
    total, n = 0.0, 0
    for batch in loader:
        cond, target = batch["cond"].to(device), batch["target"].to(device)
        total += float(model.loss(cond, target, gen)) * len(cond)
        n += len(cond)
    return total / max(n, 1)


@dataclass
class _Session:
    """Everything one training run holds: data, model, optimiser, RNG and position."""

    cfg: TrainConfig
    pcfg: PolicyConfig
    d: _Dist
    device: torch.device
    out: Path
    policy: DiffusionPolicy
    ema: EMA
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    gen: torch.Generator
    loader: DataLoader
    sampler: Any
    val_loader: DataLoader | None
    n_windows: int
    steps_per_epoch: int
    total: int
    train_json: dict
    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    log: dict = dataclasses.field(default_factory=lambda: {"steps": [], "epochs": []})


def _setup(cfg: TrainConfig, pcfg: PolicyConfig | None, resume: bool) -> _Session:
    """Device, process group, data, policy, EMA, optimiser and schedule of a (resumed) run."""
    d = _dist_from_env()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device, d.local_rank)
    if d.enabled and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    out = Path(cfg.out)
    if resume:
        if not (out / STATE_FILE).is_file():
            raise PandoraError(f"--resume: {out / STATE_FILE} does not exist; start without "
                               "--resume")
        saved = json.loads((out / CONFIG_FILE).read_text())
        pcfg = PolicyConfig.from_json(saved["policy"])
    pcfg = pcfg or PolicyConfig()

    reader = open_shards(cfg.dataset)
    train_eps, val_eps = training_episodes(reader, cfg.split, cfg.val_fraction, cfg.seed,
                                           cfg.max_songs)
    norm = fit_normalizer(reader, train_eps, pcfg.residual, pcfg.use_fingertips,
                          pcfg.use_nominal and pcfg.residual, pcfg.local_nominal,
                          pcfg.target_scaling)
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    policy = DiffusionPolicy(pcfg, norm).to(device)
    ema = EMA(policy, cfg.ema_decay, cfg.ema_power)
    loader, sampler, n_windows = _make_loader(reader, train_eps, norm, cfg, pcfg, d)
    val_loader = None
    if val_eps and d.is_main:
        val_ds = WindowDataset(reader, val_eps, norm, pcfg.horizons)
        val_loader = DataLoader(val_ds, cfg.batch_size, shuffle=False)
    steps_per_epoch = max(1, math.ceil(n_windows / cfg.batch_size))
    total = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    warmup = min(cfg.warmup_steps, int(total * _WARMUP_FRACTION_CAP))

    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, betas=cfg.betas,
                            weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_lambda(s, total, warmup, cfg.lr, cfg.lr_min)
    )
    gen = torch.Generator().manual_seed(cfg.seed * _NOISE_SEED_STRIDE + d.rank)
    model: torch.nn.Module = policy
    if d.enabled:
        model = torch.nn.parallel.DistributedDataParallel(
            policy, device_ids=[device.index] if device.type == "cuda" else None
        )
    train_json = asdict(cfg) | {"world_size": d.world_size, "train_episodes": train_eps,
                                "val_episodes": val_eps}
    s = _Session(cfg, pcfg, d, device, out, policy, ema, model, opt, sched, gen, loader, sampler,
                 val_loader, n_windows, steps_per_epoch, total, train_json)
    if resume:
        _restore(s)
    return s


def _restore(s: _Session) -> None:
    """Loads weights, EMA, optimiser, schedule, noise RNG and position from the run dir."""
    from safetensors.torch import load_file

    st = torch.load(s.out / STATE_FILE, map_location="cpu", weights_only=True)
    tensors = load_file(str(s.out / "model.safetensors"))
    s.policy.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    s.ema.module.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
    s.ema.optimization_step = int(st["ema_step"])
    s.opt.load_state_dict(st["optimizer"])
    s.sched.load_state_dict(st["scheduler"])
    rank = s.d.rank
    s.gen.set_state(st["generators"][rank] if rank < len(st["generators"])
                    else st["generators"][0])
    s.step, s.epoch = int(st["step"]), int(st["epoch"])
    s.batch_in_epoch = int(st["batch_in_epoch"])
    if (s.out / LOG_FILE).is_file():
        s.log = json.loads((s.out / LOG_FILE).read_text())


def _checkpoint(s: _Session, next_epoch: int, next_batch: int) -> None:
    """Writes the policy, the resume state, the log and the curve (rank 0)."""
    gens = [s.gen.get_state()]
    if s.d.enabled:
        gathered: list[Any] = [None] * s.d.world_size
        dist.all_gather_object(gathered, s.gen.get_state())
        gens = gathered
    if not s.d.is_main:
        return
    s.out.mkdir(parents=True, exist_ok=True)
    save_policy(s.out, s.policy, s.ema.module, s.train_json)
    state = {
        "optimizer": s.opt.state_dict(), "scheduler": s.sched.state_dict(),
        "generators": gens, "step": s.step, "epoch": next_epoch,
        "batch_in_epoch": next_batch, "ema_step": s.ema.optimization_step,
    }
    with atomic_path(s.out / STATE_FILE) as tmp:
        torch.save(state, tmp)
    write_json(s.out / LOG_FILE, s.log)
    _save_curve(s.log, s.out / CURVE_FILE)


@dataclass
class _Progress:
    """Running counters of the loop (for the log, the bar and a Ctrl-C checkpoint)."""

    bar: Any
    on_step: Callable[[int, float], None] | None
    t0: float
    samples: int = 0
    last_loss: float = float("nan")
    window_losses: list = dataclasses.field(default_factory=list)
    done_in_epoch: int = 0


def _optimiser_step(s: _Session, batch: dict, autocast: Any) -> float:
    cond = batch["cond"].to(s.device, non_blocking=True)
    target = batch["target"].to(s.device, non_blocking=True)
    with autocast:
        loss = s.model(cond, target, s.gen)
    s.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(s.policy.parameters(), s.cfg.grad_clip)
    s.opt.step()
    s.sched.step()
    s.ema.update(s.policy)
    s.step += 1
    return float(loss.detach())


def _run_epoch(s: _Session, pr: _Progress, autocast: Any) -> int:
    """Trains one epoch (from ``s.batch_in_epoch`` on); returns the last batch index seen."""
    s.sampler.set_epoch(s.epoch)
    s.policy.train()
    epoch_losses = []
    b = -1
    for b, batch in enumerate(s.loader):
        if b < s.batch_in_epoch:
            continue  # resuming mid-epoch: this epoch's first batches are done
        n = len(batch["cond"])
        pr.last_loss = _optimiser_step(s, batch, autocast)
        pr.done_in_epoch = b + 1
        pr.samples += n * s.d.world_size
        epoch_losses.append(pr.last_loss)
        pr.window_losses.append(pr.last_loss)
        if s.step % s.cfg.log_every == 0 or s.step == s.total:
            s.log["steps"].append({"step": s.step, "epoch": s.epoch,
                                   "loss": float(np.mean(pr.window_losses)),
                                   "lr": s.sched.get_last_lr()[0]})
            pr.window_losses = []
        pr.bar.advance(s.step, pr.last_loss, s.epoch)
        if pr.on_step is not None:
            pr.on_step(s.step, pr.last_loss)
        if s.step >= s.total:
            break
    finished_epoch = s.step < s.total or b + 1 >= s.steps_per_epoch
    s.batch_in_epoch = 0 if finished_epoch else b + 1
    elapsed = time.perf_counter() - pr.t0
    val = _val_loss(s.ema.module, s.val_loader, s.device) if s.d.is_main else None
    s.log["epochs"].append({
        "epoch": s.epoch, "step": s.step,
        "train_loss": float(np.mean(epoch_losses)) if epoch_losses else None,
        "val_loss": val, "lr": s.sched.get_last_lr()[0],
        "samples_per_s": pr.samples / max(elapsed, 1e-9),
    })
    if finished_epoch:
        s.epoch += 1
    pr.done_in_epoch = s.batch_in_epoch
    if s.step >= s.total or s.epoch % s.cfg.checkpoint_every == 0:
        _checkpoint(s, s.epoch, s.batch_in_epoch)
    return b


def train(
    cfg: TrainConfig,
    pcfg: PolicyConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
) -> dict:
    """Trains (or resumes) a policy on the shards at ``cfg.dataset`` into ``cfg.out``.

    Args:
        cfg: optimisation settings.
        pcfg: architecture; on resume it is read from the run directory instead.
        resume: continue from ``cfg.out``'s ``train_state.pt``.
        progress: show a rich progress bar (rank 0).
        on_step: optional callback (step, loss) after each optimiser step.

    Returns:
        Summary dict: ``steps``, ``epochs``, ``final_loss``, ``val_loss``, ``samples_per_s``,
        ``run_dir``, ``world_size``, and ``policy`` (this process's trained DiffusionPolicy).
    """
    s = _setup(cfg, pcfg, resume)
    autocast = (
        torch.autocast("cuda", dtype=torch.bfloat16) if s.device.type == "cuda"
        else contextlib.nullcontext()
    )
    pr = _Progress(_Bar(progress and s.d.is_main, s.total, s.step), on_step,
                   time.perf_counter(), done_in_epoch=s.batch_in_epoch)
    try:
        while s.step < s.total and s.epoch < cfg.epochs:
            _run_epoch(s, pr, autocast)
    except KeyboardInterrupt:
        # Ctrl-C: keep what was learnt so far; `--resume` continues from this very batch. The
        # interrupt is handled here, so the save it asks for may commit.
        interrupts.reset()
        if not s.d.enabled:
            _checkpoint(s, s.epoch, pr.done_in_epoch)
        raise
    finally:
        pr.bar.close()
    elapsed = time.perf_counter() - pr.t0
    summary = {
        "run_dir": str(s.out), "steps": s.step, "epochs": s.epoch, "final_loss": pr.last_loss,
        "val_loss": s.log["epochs"][-1]["val_loss"] if s.log["epochs"] else None,
        "samples_per_s": pr.samples / max(elapsed, 1e-9), "world_size": s.d.world_size,
        "train_windows": s.n_windows, "device": str(s.device),
    }
    if s.d.enabled:
        dist.barrier()
    summary["policy"] = s.policy
    return summary


class _Bar:
    """A rich progress bar with the running loss (a no-op when disabled)."""

    def __init__(self, enabled: bool, total: int, start: int) -> None:
        self._p = None
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._p = Progress(
            TextColumn("[bold]train[/] epoch {task.fields[epoch]}"), BarColumn(),
            MofNCompleteColumn(), TextColumn("loss {task.fields[loss]:.4f}"),
            TimeElapsedColumn(), TimeRemainingColumn(),
        )
        self._p.start()
        self._task = self._p.add_task("train", total=total, completed=start, loss=float("nan"),
                                      epoch=0)

    def advance(self, step: int, loss: float, epoch: int) -> None:
        if self._p is not None:
            self._p.update(self._task, completed=step, loss=loss, epoch=epoch)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
