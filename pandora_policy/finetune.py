"""Reward-weighted fine-tuning of the diffusion policy with the composite reward.

Each iteration, for every song, the current policy plays ``rollouts_per_iter`` closed-loop
episodes in RoboPianist with *stochastic* DDIM (eta > 0), so the rollouts differ. Every executed
chunk (Ta steps, sampled from the last To observations) is scored with
:func:`pandora_policy.rewards.composite.score_chunks`: task, audio and style over the chunk's
steps plus the oracle's per-hand term for the whole performance. The chunk's sampled action
sequence (Tp steps, normalised) becomes a training target for its own conditioning, weighted by

    w_{k,c} = exp(R_{k,c} / beta) / mean_k' exp(R_{k',c} / beta)

i.e. exp(R/beta) normalised over the song's K rollouts at the same chunk position (mean weight 1;
comparing chunks at the same place in the song removes the difficulty of the passage itself).
The update minimises the weighted DDPM denoising loss mean(w * loss) with AdamW, gradient
clipping and an EMA of the weights (the EMA is what is saved as ``ema.*`` and evaluated).

Before and after, every song is evaluated deterministically (eta = 0) with the EMA weights:
RoboPianist F1 (and precision, recall, note-onset F1) and the composite reward R. Output: a run
directory in the same format as ``pandora train`` (loadable by ``pandora eval``) plus
``finetune.json`` with the before/after figures and the per-iteration log.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pandora_data.errors import PandoraError
from pandora_data.workdir import write_json

from .data import FINGERTIPS, NOMINAL, open_shards
from .env import SongEnv, StepRecord, episode_midi, temp_midi_dir
from .evaluate import rollout, select_episodes
from .policy import EMA, DiffusionPolicy, load_policy, save_policy
from .rewards.composite import RewardWeights, Rollout, score_chunks, score_rollout
from .rewards.oracle import ORACLE_KINDS, make_oracle
from .train import resolve_device

RESULT_FILE = "finetune.json"
_METRICS = ("precision", "recall", "f1", "onset_f1")
_SEED_STRIDE = 10_007  # separates the exploration noise stream from the loss noise stream
_STYLE_HINTS_KEY = "style_hints"  # optional episode meta entry passed to the oracle
# The exploration rollouts start DDIM from unit noise whatever the checkpoint evaluates with: the
# reward weights re-weight samples of the policy's own distribution, not of its zero-noise flow.
# (Neither raises the demo's F1 at 2 iterations: 0.693 -> 0.675 from zero noise, 0.671 -> 0.634
# from unit noise on the 80-epoch demo policy.)
_EXPLORE_TEMPERATURE = 1.0
_EMA_MAX_DECAY = 0.99  # a fine-tune is short: a long-memory EMA would barely move


@dataclass
class FinetuneConfig:
    """Fine-tuning settings (saved in ``config.json``'s ``train`` section and finetune.json)."""

    checkpoint: str
    dataset: str
    out: str
    oracle: str
    iterations: int
    rollouts_per_iter: int
    beta: float
    ddim_steps: int
    eta: float
    lr: float
    grad_steps: int
    batch_size: int
    grad_clip: float
    seed: int
    audio: bool


@dataclass
class _Song:
    name: str
    env: SongEnv
    nominal: np.ndarray
    human: np.ndarray | None
    style_hints: str


def _sample_rollout(
    env: SongEnv,
    nominal: np.ndarray,
    policy: DiffusionPolicy,
    human: np.ndarray | None,
    steps: int,
    eta: float,
    gen: torch.Generator,
) -> tuple[StepRecord, np.ndarray, np.ndarray]:
    """A receding-horizon rollout (:func:`pandora_policy.evaluate.rollout`) that also keeps, per
    chunk, the conditioning and the sampled normalised chunk.

    Returns:
        (physics record, conds (n_chunks, C), chunks (n_chunks, Tp, A)).
    """
    import dataclasses

    conds, samples = [], []

    def keep(cond: torch.Tensor, y: np.ndarray) -> None:
        conds.append(cond[0].cpu().numpy())
        samples.append(y)

    evaluated = policy.config
    policy.config = dataclasses.replace(evaluated, temperature=_EXPLORE_TEMPERATURE)
    try:
        res = rollout(env, nominal, policy, human, steps, eta, on_chunk=keep, generator=gen)
    finally:
        policy.config = evaluated
    return res.record, np.stack(conds), np.stack(samples)


def _as_rollout(rec: StepRecord, song: _Song) -> Rollout:
    n = len(rec.key_states)
    if song.human is None:
        human = np.full((n, 10, 3), np.nan, dtype=np.float32)
    else:
        human = song.human[np.minimum(np.arange(n), len(song.human) - 1)]
    return Rollout(key_states=rec.key_states, sustain=rec.sustain.astype(np.float32),
                   goal=rec.goal, fingertips_robot=rec.fingertips, fingertips_human=human,
                   dt=song.env.control_timestep, song_id=song.name, style_hints=song.style_hints)


def chunk_weights(rewards: np.ndarray, beta: float) -> np.ndarray:
    """exp(R / beta) normalised per chunk position over the K rollouts (mean 1 per column).

    Args:
        rewards: (K, n_chunks) chunk rewards of one song's K rollouts.
        beta: temperature, in reward units (> 0).

    Returns:
        (K, n_chunks) weights.
    """
    if beta <= 0:
        raise ValueError("beta must be > 0")
    z = rewards / beta
    e = np.exp(z - z.max(axis=0, keepdims=True))  # stable: the max is removed per column
    return e / e.mean(axis=0, keepdims=True)


def _evaluate(songs: list[_Song], policy: DiffusionPolicy, steps: int, seed: int, oracle,
              weights: RewardWeights) -> dict[str, dict]:
    """Deterministic (eta = 0) rollout per song: metrics and composite reward."""
    out = {}
    for s in songs:
        res = rollout(s.env, s.nominal, policy, s.human, steps, eta=0.0, seed=seed)
        rep = score_rollout(_as_rollout(res.record, s), oracle, weights)
        out[s.name] = {**{m: float(res.metrics[m]) for m in _METRICS}, "R": rep["R"],
                       "oracle": rep["oracle"]}
    return out


def _mean(per_song: dict[str, dict]) -> dict:
    keys = (*_METRICS, "R")
    return {k: float(np.mean([v[k] for v in per_song.values()])) for k in keys}


def _check_args(oracle: str, eta: float, rollouts_per_iter: int, iterations: int) -> None:
    if oracle not in ORACLE_KINDS:
        raise PandoraError(f"--oracle {oracle!r}: use one of {', '.join(ORACLE_KINDS)}")
    if eta <= 0:
        raise PandoraError(f"eta={eta}: exploration rollouts need stochastic DDIM (eta > 0)")
    if rollouts_per_iter < 2:
        raise PandoraError("rollouts_per_iter must be >= 2: weights compare rollouts")
    if iterations < 0:
        raise PandoraError("iterations must be >= 0")


def _load_songs(dataset: Path, songs: Sequence[str] | None, tmp: str) -> list[_Song]:
    reader = open_shards(dataset)
    out = []
    for i in select_episodes(reader, songs):
        meta = reader.episode_meta(i)
        frames = reader.episode(i)
        extra = meta.get("meta") or {}
        out.append(_Song(meta["song_id"], SongEnv(episode_midi(meta, tmp)), frames[NOMINAL],
                         frames.get(FINGERTIPS), str(extra.get(_STYLE_HINTS_KEY, ""))))
    return out


@dataclass
class _Batch:
    """One iteration's training chunks: conditioning, sampled targets, weights, rewards."""

    cond: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor
    rewards: list[np.ndarray]


def _collect(song_list: list[_Song], policy: DiffusionPolicy, cfg: FinetuneConfig,
             rollout_gen: torch.Generator, orc_arg: Any, w: RewardWeights,
             dev: torch.device) -> _Batch:
    """K stochastic rollouts per song, their chunks scored and weighted per chunk position."""
    ta = policy.config.n_act
    policy.eval()
    conds, targets, wts, rewards = [], [], [], []
    for s in song_list:
        song_r, song_c, song_x = [], [], []
        for _ in range(cfg.rollouts_per_iter):
            rec, c, x = _sample_rollout(s.env, s.nominal, policy, s.human, cfg.ddim_steps,
                                        cfg.eta, rollout_gen)
            r = score_chunks(_as_rollout(rec, s), ta, orc_arg, w, audio=cfg.audio)
            n = min(len(r), len(c))
            song_r.append(r[:n])
            song_c.append(c[:n])
            song_x.append(x[:n])
        n = min(len(r) for r in song_r)
        rr = np.stack([r[:n] for r in song_r])
        wt = chunk_weights(rr, cfg.beta)
        for k in range(cfg.rollouts_per_iter):
            conds.append(song_c[k][:n])
            targets.append(song_x[k][:n])
            wts.append(wt[k])
        rewards.append(rr)
    return _Batch(torch.from_numpy(np.concatenate(conds)).to(dev),
                  torch.from_numpy(np.concatenate(targets)).to(dev),
                  torch.from_numpy(np.concatenate(wts).astype(np.float32)).to(dev), rewards)


def _update(policy: DiffusionPolicy, ema: EMA, opt: torch.optim.Optimizer, b: _Batch,
            cfg: FinetuneConfig, batch_rng: np.random.Generator,
            noise_gen: torch.Generator) -> list[float]:
    """``grad_steps`` minibatch steps of the weighted denoising loss; returns their losses."""
    policy.train()
    losses = []
    dev = b.cond.device
    for _ in range(cfg.grad_steps):
        idx = torch.from_numpy(batch_rng.choice(len(b.cond), min(cfg.batch_size, len(b.cond)),
                                                replace=False)).to(dev)
        per = policy.loss(b.cond[idx], b.target[idx], noise_gen, reduction="none")
        loss = (b.weight[idx] * per).sum() / b.weight[idx].sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        opt.step()
        ema.update(policy)
        losses.append(float(loss.detach()))
    return losses


def run(
    checkpoint: Path,
    dataset: Path,
    out: Path | None = None,
    oracle: str = "local",
    iterations: int = 5,
    rollouts_per_iter: int = 4,
    beta: float = 0.05,
    ddim_steps: int | None = None,
    eta: float = 1.0,
    songs: Sequence[str] | None = None,
    device: str = "auto",
    seed: int = 0,
    lr: float = 1e-5,
    grad_steps: int = 10,
    batch_size: int = 64,
    grad_clip: float = 1.0,
    audio: bool = True,
    weights: RewardWeights | None = None,
    log: Callable[[str], None] | None = print,
) -> dict:
    """Fine-tunes a trained run with the composite reward; writes a new run directory.

    Args:
        checkpoint: run directory written by ``pandora train``.
        dataset: shard store with the songs (episodes carrying their aligned MIDI).
        out: output run directory (default ``<checkpoint>-finetune-<oracle>`` next to it).
        oracle: "none", "local" (default) or "http" (``PANDORA_LLM_*`` env vars).
        iterations: rollout + update rounds.
        rollouts_per_iter: stochastic rollouts per song per iteration (>= 2 to compare).
        beta: temperature of exp(R / beta), in reward units.
        ddim_steps: DDIM steps (default: the checkpoint's).
        eta: DDIM eta of the exploration rollouts (> 0; evaluation uses 0).
        songs: song ids (default: every song in the dataset).
        device: "auto", "cpu" or "cuda".
        seed: seed of the DDIM noise and minibatch order.
        lr: AdamW learning rate.
        grad_steps: optimiser steps per iteration (minibatches drawn from that iteration's chunks).
        batch_size: minibatch size (chunks).
        grad_clip: gradient-norm clip.
        audio: include the audio term in the chunk rewards (slower).
        weights: composite reward weights (default :class:`RewardWeights`).
        log: progress messages (None: silent).

    Returns:
        The finetune.json content: ``f1_before``, ``f1_after``, ``reward_before``,
        ``reward_after`` (means over songs), ``songs`` (per song ``before`` / ``after`` with
        precision, recall, f1, onset_f1, R), ``mean``, ``iterations_log``, ``config``, ``out``.
    """
    say = log or (lambda _m: None)
    _check_args(oracle, eta, rollouts_per_iter, iterations)
    checkpoint = Path(checkpoint)
    out = Path(out) if out is not None else checkpoint.with_name(
        f"{checkpoint.name}-finetune-{oracle}")
    dev = resolve_device(device)
    w = weights or RewardWeights()
    orc = make_oracle(oracle)
    orc_arg = "none" if orc is None else orc
    policy = load_policy(checkpoint, use_ema=True, device=dev)
    steps = int(ddim_steps or policy.config.ddim_steps)
    ema = EMA(policy, max_decay=_EMA_MAX_DECAY)
    opt = torch.optim.AdamW(policy.parameters(), lr=lr)
    torch.manual_seed(seed)
    noise_gen = torch.Generator().manual_seed(seed)  # denoising-loss noise
    rollout_gen = torch.Generator().manual_seed(seed + _SEED_STRIDE)  # exploration noise
    batch_rng = np.random.default_rng(seed)
    cfg = FinetuneConfig(str(checkpoint), str(dataset), str(out), oracle, iterations,
                         rollouts_per_iter, beta, steps, eta, lr, grad_steps, batch_size,
                         grad_clip, seed, audio)
    history: list[dict] = []
    with temp_midi_dir() as tmp:
        song_list = _load_songs(dataset, songs, tmp)
        say(f"finetune: {len(song_list)} song(s), oracle {oracle}, {iterations} iteration(s) x "
            f"{rollouts_per_iter} rollouts, DDIM {steps} steps eta {eta}")
        before = _evaluate(song_list, ema.module, steps, seed, orc_arg, w)
        say(f"before: F1 {_mean(before)['f1']:.3f}, R {_mean(before)['R']:.3f}")
        for it in range(iterations):
            t0 = time.perf_counter()
            b = _collect(song_list, policy, cfg, rollout_gen, orc_arg, w, dev)
            losses = _update(policy, ema, opt, b, cfg, batch_rng, noise_gen)
            all_r = np.concatenate([r.ravel() for r in b.rewards])
            entry = {
                "iteration": it, "chunks": int(len(b.cond)),
                "chunk_reward_mean": float(all_r.mean()), "chunk_reward_std": float(all_r.std()),
                "weight_max": float(b.weight.max()),
                "loss": float(np.mean(losses)) if losses else None,
                "wall_s": time.perf_counter() - t0,
            }
            history.append(entry)
            say(f"iteration {it + 1}/{iterations}: chunk R {entry['chunk_reward_mean']:.3f} "
                f"± {entry['chunk_reward_std']:.3f}, weighted loss {entry['loss']:.4f}")
        policy.eval()
        save_policy(out, policy, ema.module, {"finetune": asdict(cfg)})
        after = _evaluate(song_list, ema.module, steps, seed, orc_arg, w)
    return _result(out, orc, before, after, history, cfg, w, say)


def _result(out: Path, orc: Any, before: dict, after: dict, history: list[dict],
            cfg: FinetuneConfig, w: RewardWeights, say: Callable[[str], None]) -> dict:
    mb, ma = _mean(before), _mean(after)
    say(f"after: F1 {ma['f1']:.3f} (before {mb['f1']:.3f}), R {ma['R']:.3f} "
        f"(before {mb['R']:.3f})")
    result = {
        "out": str(out), "oracle": orc.name if orc is not None else "none",
        "f1_before": mb["f1"], "f1_after": ma["f1"],
        "reward_before": mb["R"], "reward_after": ma["R"],
        "songs": [{"song": k, "before": before[k], "after": after[k]} for k in before],
        "mean": {"before": mb, "after": ma},
        "iterations_log": history,
        "config": asdict(cfg),
        "weights": asdict(w),
    }
    write_json(out / RESULT_FILE, result)
    return result
