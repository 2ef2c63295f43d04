"""Closed-loop evaluation in RoboPianist: policy rollouts vs the open-loop nominal, metrics and tables.

For each evaluated song (one shard episode carrying its aligned MIDI), two rollouts run in
RoboPianist's physics: the nominal alone (``action.nominal``, the plan's IK action with the
feed-forward learnt over its open-loop replays, replayed open-loop) and the policy
in the loop with a receding horizon — every Ta steps it samples a Tp-step chunk with DDIM from the
last To observations and executes Ta of its actions (from the current step on), each added to the
episode's nominal (residual policies). Metrics come from :mod:`pandora_data.metrics`: RoboPianist's
key-press precision/recall/F1 and note-onset F1. When the composite reward module
(:mod:`pandora_policy.rewards.composite`) is available its terms are added per song and hand.

Outputs in ``<run>/eval/``: ``eval.json`` (``songs``: per song ``song``, ``policy`` and ``nominal``
with ``precision``, ``recall``, ``f1``, ``onset_f1``; ``mean`` likewise) and ``eval.md`` (a table
shaped like the seed paper's Table I: methods as rows, metrics as columns).
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pandora_data.errors import PandoraError, choices_hint
from pandora_data.metrics import onset_f1, robopianist_prf
from pandora_data.workdir import write_json, write_text

from .data import ACTION, ALL_SPLITS, FINGERTIPS, NOMINAL, open_shards, split_pool
from .env import ResidualActions, SongEnv, StepRecord, episode_midi, temp_midi_dir
from .policy import DiffusionPolicy, load_policy

METRICS = ("precision", "recall", "f1", "onset_f1")
_METRIC_TITLES = {"precision": "Precision", "recall": "Recall", "f1": "F1",
                  "onset_f1": "Onset F1"}
NOMINAL_NAME = "open-loop nominal"
EXPERT_NAME = "Expert (demonstration)"
POLICY_NAME = "Residual DDIM policy"
ABSOLUTE_POLICY_NAME = "DDIM policy (absolute)"
EVAL_DIR = "eval"
DEFAULT_BATCH_ROLLOUTS = 8  # policy rollouts in one lock-step DDIM batch (memory: one env each)


@dataclass
class RolloutResult:
    """One closed-loop rollout: physics record, metrics and timing."""

    record: StepRecord
    metrics: dict
    steps: int
    wall_s: float
    policy_s: float  # time spent sampling chunks
    chunks: int


def metrics_of(record: StepRecord) -> dict:
    """RoboPianist P/R/F1 and note-onset F1 (plus onset P/R) of one rollout."""
    prf = robopianist_prf(record.key_states, record.goal)
    on = onset_f1(record.key_states, record.goal)
    return {**prf, "onset_f1": on["f1"], "onset_precision": on["precision"],
            "onset_recall": on["recall"]}


def rollout(
    env: SongEnv,
    nominal: np.ndarray | None,
    policy: DiffusionPolicy | None = None,
    human_fingertips: np.ndarray | None = None,
    ddim_steps: int | None = None,
    eta: float | None = None,
    seed: int = 0,
    on_frame: Callable[[SongEnv], None] | None = None,
    on_chunk: Callable[[torch.Tensor, np.ndarray], None] | None = None,
    generator: torch.Generator | None = None,
) -> RolloutResult:
    """Plays one episode with the policy in the loop (or the nominal alone when ``policy=None``).

    Args:
        env: the song's environment.
        nominal: (N, 45) IK nominal actions of the episode (None only for absolute policies).
        policy: the diffusion policy, or None to replay the nominal.
        human_fingertips: (N, 10, 3) episode fingertips (conditioning when the policy uses them).
        ddim_steps: DDIM steps (default: the policy's).
        eta: DDIM eta (default: the policy's, 0 = deterministic).
        seed: RNG seed for the initial DDIM noise.
        on_frame: called after every step (e.g. a video recorder).
        on_chunk: called with each chunk's conditioning (1, C) and normalised sample (Tp, A)
            (fine-tuning learns from them).
        generator: RNG for the DDIM noise (default: a fresh one seeded with ``seed``).
    """
    gen = generator if generator is not None else torch.Generator().manual_seed(seed)
    (res,) = rollouts(
        [env], [nominal], policy, [human_fingertips], ddim_steps, eta, [gen],
        on_frame=None if on_frame is None else lambda _j, e: on_frame(e),
        on_chunk=None if on_chunk is None else lambda _j, c, y: on_chunk(c, y))
    return res


@dataclass
class _Lane:
    """One rollout of a lock-step batch: its env, actions, observation history and chunk."""

    env: SongEnv
    actions: ResidualActions
    human: np.ndarray | None
    gen: torch.Generator
    history: deque
    obs: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    chunk: np.ndarray | None = None
    ci: int = 0
    chunks: int = 0
    policy_s: float = 0.0
    wall_s: float = 0.0
    done: bool = False


def _frame(lane: _Lane, policy: DiffusionPolicy, t: int) -> dict[str, np.ndarray]:
    frame = dict(lane.obs)
    if policy.config.use_fingertips:
        if lane.human is None:
            raise PandoraError("this policy needs observation.fingertips in the episode")
        frame[FINGERTIPS] = lane.human[min(t, len(lane.human) - 1)]
    if policy.normalizer.use_nominal:
        frame[NOMINAL] = lane.actions.nominal_at(t)
    return frame


def _window(history: deque, n_obs: int) -> dict[str, np.ndarray]:
    window = list(history)
    window = [window[0]] * (n_obs - len(window)) + window  # pad like training
    return {k: np.stack([f[k] for f in window]) for k in window[-1]}


def _local(lane: _Lane, policy: DiffusionPolicy, t: int) -> dict[str, np.ndarray] | None:
    """The prediction window's raw local frames at step ``t`` (the nominal of its Tp steps,
    indexed as in training: past the episode's end the last step repeats), or None."""
    if not policy.local_dim:
        return None
    nominal = lane.actions.nominal
    return {NOMINAL: nominal[policy.config.horizons.pred_index(t, len(nominal))]}


def _sample_chunks(lanes: list[_Lane], policy: DiffusionPolicy, ddim_steps: int | None,
                   eta: float | None, on_chunk: Callable | None, index: list[int],
                   t: int) -> None:
    """One batched DDIM call for every lane whose chunk is used up (``index``: their numbers).

    Each lane's initial noise comes from its own generator, so a rollout's chunks do not
    depend on which other rollouts share its batch (eta = 0).
    """
    h = policy.config.horizons
    ts = time.perf_counter()
    cond = torch.cat([policy.cond_from_frames(_window(ln.history, h.n_obs), _local(ln, policy, t))
                      for ln in lanes])
    shape = (1, policy.config.n_pred, policy.config.action_dim)
    x_init = policy.config.temperature * torch.cat(
        [torch.randn(shape, generator=ln.gen, device="cpu") for ln in lanes])
    y = policy.sample_normalized(cond, ddim_steps, eta, lanes[0].gen, x_init)
    y = y.float().cpu().numpy()
    pred = policy.normalizer.features["target"].unnormalize(y)
    share = (time.perf_counter() - ts) / len(lanes)
    for r, (ln, j) in enumerate(zip(lanes, index, strict=True)):
        ln.policy_s += share
        if on_chunk is not None:
            on_chunk(j, cond[r : r + 1], y[r])
        ln.chunk = pred[r, h.n_obs - 1 : h.n_obs - 1 + h.n_act]
        ln.ci, ln.chunks = 0, ln.chunks + 1


def rollouts(
    envs: Sequence[SongEnv],
    nominals: Sequence[np.ndarray | None],
    policy: DiffusionPolicy | None = None,
    humans: Sequence[np.ndarray | None] | None = None,
    ddim_steps: int | None = None,
    eta: float | None = None,
    generators: Sequence[torch.Generator] | None = None,
    seed: int = 0,
    on_frame: Callable[[int, SongEnv], None] | None = None,
    on_chunk: Callable[[int, torch.Tensor, np.ndarray], None] | None = None,
) -> list[RolloutResult]:
    """Plays several episodes in lock step, the policy's chunks of all of them in one DDIM batch.

    Every rollout starts at step 0 and re-plans every Ta steps, so their chunks fall due together;
    one batched denoiser call serves them all. Arguments as :func:`rollout`, one entry per
    rollout; ``generators`` default to one seeded with ``seed`` each (the same noise a single
    rollout gets); callbacks get the rollout's number first.
    """
    k = len(envs)
    residual = policy.config.residual if policy is not None else True
    n_obs = policy.config.n_obs if policy is not None else 1
    gens = list(generators) if generators is not None else [
        torch.Generator().manual_seed(seed) for _ in range(k)]
    lanes = [_Lane(env, ResidualActions(nom, residual), hum, g, deque(maxlen=n_obs))
             for env, nom, hum, g in zip(envs, nominals, humans or [None] * k, gens, strict=True)]
    for ln in lanes:
        ln.obs = ln.env.reset()
    t0 = time.perf_counter()
    t = 0
    while not all(ln.done for ln in lanes):
        live = [j for j, ln in enumerate(lanes) if not ln.done]
        if policy is not None:
            for j in live:
                lanes[j].history.append(_frame(lanes[j], policy, t))
            due = [j for j in live
                   if lanes[j].chunk is None or lanes[j].ci >= policy.config.n_act]
            if due:
                _sample_chunks([lanes[j] for j in due], policy, ddim_steps, eta, on_chunk, due, t)
        for j in live:
            ln = lanes[j]
            if policy is None:
                a = ln.actions.nominal_at(t)
            else:
                a = ln.actions(t, ln.chunk[ln.ci])
                ln.ci += 1
            ln.obs, over = ln.env.step(a)
            if on_frame is not None:
                on_frame(j, ln.env)
            if over or t + 1 >= ln.env.num_steps:
                ln.done, ln.wall_s = True, time.perf_counter() - t0
        t += 1
    out = []
    for ln in lanes:
        rec = ln.env.record()
        out.append(RolloutResult(rec, metrics_of(rec), len(rec.key_states), ln.wall_s,
                                 ln.policy_s, ln.chunks))
    return out


def _reward_terms(rec: StepRecord, human: np.ndarray | None, dt: float, song: str,
                  oracle: str) -> dict | None:
    """Composite reward terms of a rollout, when the rewards module provides them."""
    try:
        from .rewards import composite
    except ImportError:
        return None
    if not hasattr(composite, "score_rollout") or not hasattr(composite, "Rollout"):
        return None
    n = len(rec.key_states)
    if human is None:
        human = np.full((n, 10, 3), np.nan, dtype=np.float32)
    human = human[np.minimum(np.arange(n), len(human) - 1)]
    ro = composite.Rollout(key_states=rec.key_states, sustain=rec.sustain, goal=rec.goal,
                           fingertips_robot=rec.fingertips, fingertips_human=human, dt=dt,
                           song_id=song)
    out = composite.score_rollout(ro, oracle=oracle)
    if dataclasses.is_dataclass(out):
        out = dataclasses.asdict(out)
    elif hasattr(out, "to_json"):
        out = out.to_json()
    return _jsonable(out)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def is_midi_source(song: str) -> bool:
    """A --songs entry naming a MIDI (path, URL or robopianist:<file>) rather than a song id."""
    from pandora_data.manifest import MUSIC21_SCHEME, ROBOPIANIST_SCHEME

    return song.startswith((ROBOPIANIST_SCHEME, MUSIC21_SCHEME)) or song.lower().split(
        "?")[0].endswith((".mid", ".midi"))


def select_episodes(reader: Any, songs: Sequence[str] | None, split: str = ALL_SPLITS
                    ) -> list[int]:
    """Episode indices to evaluate: the first episode of each requested song of ``split``
    (default: every song of the split; ``all``: of the dataset).

    Entries that name a MIDI file (see :func:`is_midi_source`) are skipped here: they have no
    episode and are planned by :func:`planned_episode`.
    """
    ids = reader.song_ids()
    first: dict[str, int] = {}
    for i in split_pool(reader, split):
        first.setdefault(ids[i], i)
    if not songs:
        return list(first.values())
    missing = [s for s in songs if s not in first and not is_midi_source(s)]
    if missing:
        where = "the dataset" if split == ALL_SPLITS else f"split {split!r}"
        raise PandoraError(f"--songs: {', '.join(missing)} not in {where}; its "
                           f"{choices_hint(missing[0], list(first))} (or give a MIDI path/URL "
                           "to plan it)")
    return [first[s] for s in songs if s in first]


def planned_episode(midi: str, workdir: Path) -> tuple[str, dict[str, np.ndarray], Path]:
    """(song id, episode columns, aligned MIDI) of a song with no episode in the dataset.

    The MIDI-only planner and the IK retargeting of ``pandora-data`` give its nominal, through the
    same stage code (fetch, align, retarget) that builds datasets.
    """
    from pandora_data import runner
    from pandora_data.manifest import MUSIC21_SCHEME, ROBOPIANIST_SCHEME, Song, single
    from pandora_data.tables import read_table
    from pandora_data.workdir import SongDir

    if midi.startswith(ROBOPIANIST_SCHEME):
        stem = Path(midi[len(ROBOPIANIST_SCHEME):]).stem
        song = Song(id="".join(c if c.isalnum() else "-" for c in stem.lower()).strip("-"), midi=midi)
    elif midi.startswith(MUSIC21_SCHEME):
        from pandora_data.music.corpus import song_id

        song = Song(id=song_id(midi[len(MUSIC21_SCHEME):]), midi=midi)
    else:
        (song,) = single(midi, None)
    (res,) = runner.run_songs([song], workdir, ["fetch", "align", "retarget"], show_progress=False)
    if not res.ok:
        raise PandoraError(f"--songs {midi}: could not plan a nominal ({res.error})")
    wd = SongDir.of(workdir, song.id)
    cols, _ = read_table(wd.episode)
    return song.id, cols, wd.aligned_midi


def _mean(rows: list[dict], key: str) -> dict:
    return {m: float(np.mean([r[key][m] for r in rows])) for m in METRICS}


def markdown_table(result: dict) -> str:
    """The seed paper's Table I shape: methods x metrics (mean over songs), then per song."""
    policy_name = POLICY_NAME if result.get("residual", True) else ABSOLUTE_POLICY_NAME
    head = "| Method | " + " | ".join(_METRIC_TITLES[m] for m in METRICS) + " |"
    sep = "|---|" + "---:|" * len(METRICS)

    def row(name: str, d: dict) -> str:
        return f"| {name} | " + " | ".join(f"{d[m]:.3f}" for m in METRICS) + " |"

    mean = result["mean"]
    methods = ((NOMINAL_NAME, "nominal"), (policy_name, "policy"), (EXPERT_NAME, "expert"))
    ta = f", {result['n_act']} of each chunk's steps executed" if "n_act" in result else ""
    if result.get("temperature", 1.0):
        ta += f", noise temperature {result['temperature']:g}"
    lines = [f"Mean over {len(result['songs'])} song(s), DDIM {result['ddim_steps']} steps{ta}"
             + (f"; the expert's over the {mean['expert_songs']} with an episode."
                if mean.get("expert") else "."), "", head, sep]
    lines += [row(name, mean[key]) for name, key in methods if mean.get(key)] + [""]
    lines += ["| Song | Method | " + " | ".join(_METRIC_TITLES[m] for m in METRICS) + " |",
              "|---|---|" + "---:|" * len(METRICS)]
    for s in result["songs"]:
        for name, key in methods:
            if s.get(key):
                lines.append(f"| {s['song']} | {name} | "
                             + " | ".join(f"{s[key][m]:.3f}" for m in METRICS) + " |")
    return "\n".join(lines) + "\n"


@dataclass
class _Item:
    """One song to evaluate: its episode columns and environment."""

    song: str
    episode: int | None
    frames: dict[str, np.ndarray]
    env: SongEnv


def _open_items(reader: Any, items: Sequence[int | str], tmp: Path,
                say: Callable[[str], None]) -> list[_Item]:
    out = []
    for item in items:
        if isinstance(item, str):
            say(f"{item}: no episode in the dataset; planning its nominal (MIDI-only planner)")
            song, frames, midi = planned_episode(item, tmp / "planned")
            out.append(_Item(song, None, frames, SongEnv(midi)))
        else:
            meta = reader.episode_meta(item)
            out.append(_Item(meta["song_id"], item, reader.episode(item),
                             SongEnv(episode_midi(meta, tmp))))
    return out


def _song_row(it: _Item, base: RolloutResult, pol: RolloutResult, expert: RolloutResult | None,
              oracle: str, recorder: _VideoRecorder | None) -> dict:
    """eval.json's entry of one song: metrics of the rollouts, timing, reward terms, video.

    Where the song has an episode, its expert ``action`` (the demonstration the policy learnt
    from) is replayed in the same environment too: the ceiling the policy is measured against.
    """
    row: dict[str, Any] = {
        "song": it.song, "episode": it.episode, "steps": pol.steps,
        "policy": pol.metrics, "nominal": base.metrics,
        "expert": expert.metrics if expert is not None else None,
        "timing": {"policy_rollout_s": pol.wall_s, "policy_sampling_s": pol.policy_s,
                   "chunks": pol.chunks, "nominal_rollout_s": base.wall_s,
                   "ms_per_chunk": 1e3 * pol.policy_s / max(pol.chunks, 1)},
    }
    if recorder is not None:
        row["video"] = recorder.finish(pol.record, it.env.control_timestep)
    human = it.frames.get(FINGERTIPS)
    rewards = {}
    for key, res in (("policy", pol), ("nominal", base)):
        terms = _reward_terms(res.record, human, it.env.control_timestep, it.song, oracle)
        if terms is not None:
            rewards[key] = terms
    if rewards:
        row["rewards"] = rewards
    return row


def _evaluate_items(checkpoint: str, dataset: str, items: Sequence[int | str], steps: int,
                    seed: int, device: str, use_ema: bool, oracle: str, video: bool, out: str,
                    lanes: int, n_act: int | None = None, temperature: float | None = None,
                    threads: int | None = None,
                    log: Callable[[str], None] | None = None) -> list[dict]:
    """Rows of ``items`` evaluated in this process; policy rollouts ``lanes`` at a time in one
    DDIM batch. Module-level so that ``--jobs`` workers can run it."""
    if threads:
        torch.set_num_threads(threads)
    say = log or (lambda _m: None)
    policy = _inference(load_policy(checkpoint, use_ema=use_ema, device=device), n_act,
                        temperature)
    reader = open_shards(dataset)
    rows = []
    with temp_midi_dir() as tmp:
        for b in range(0, len(items), lanes):
            batch = _open_items(reader, items[b : b + lanes], Path(tmp), say)
            bases, experts = [], []
            for it in batch:
                say(f"{it.song}: nominal and expert rollouts ({it.env.num_steps} steps)")
                bases.append(rollout(it.env, it.frames[NOMINAL]))
                experts.append(rollout(it.env, it.frames[ACTION]) if it.episode is not None
                               else None)
            say(f"{', '.join(it.song for it in batch)}: policy rollouts, DDIM {steps} steps, "
                f"{len(batch)} in one batch")
            recs = [_VideoRecorder(Path(out) / f"{it.song}.mp4", it.env) if video else None
                    for it in batch]
            pols = rollouts([it.env for it in batch], [it.frames[NOMINAL] for it in batch],
                            policy, [it.frames.get(FINGERTIPS) for it in batch], steps,
                            seed=seed,
                            on_frame=(lambda j, e, r=recs: r[j].add(e)) if video else None)
            rows += [_song_row(it, base, pol, exp, oracle, rec)
                     for it, base, pol, exp, rec in zip(batch, bases, pols, experts, recs,
                                                        strict=True)]
    return rows


def _inference(policy: DiffusionPolicy, n_act: int | None, temperature: float | None
               ) -> DiffusionPolicy:
    """The policy executing ``n_act`` steps of each chunk and sampling from ``temperature``
    times the initial noise (None: the checkpoint's).

    Raises:
        PandoraError: ``n_act`` does not fit the checkpoint's prediction horizon, or the
            temperature is negative.
    """
    from .data import Horizons

    c = policy.config
    if n_act is not None:
        try:
            Horizons(c.n_obs, c.n_pred, n_act)
        except ValueError as e:
            raise PandoraError(f"--n-act {n_act}: {e}; the checkpoint predicts {c.n_pred} steps "
                               f"from {c.n_obs} observed, so give 1..{c.n_pred - c.n_obs + 1}"
                               ) from e
        c = dataclasses.replace(c, n_act=n_act)
    if temperature is not None:
        if temperature < 0:
            raise PandoraError(f"--temperature {temperature}: give 0 (deterministic) or more")
        c = dataclasses.replace(c, temperature=float(temperature))
    policy.config = c
    return policy


def _worker_log(msg: str) -> None:
    """Progress of a ``--jobs`` worker: one line on stderr (module-level, so it pickles)."""
    import os
    import sys

    print(f"[eval worker {os.getpid()}] {msg}", file=sys.stderr, flush=True)


def _evaluate_parallel(jobs: int, items: list[int | str], kwargs: dict,
                       say: Callable[[str], None]) -> list[dict]:
    """Songs split round-robin over ``jobs`` worker processes; rows in ``items``' order."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    groups = [items[g::jobs] for g in range(jobs) if items[g::jobs]]
    say(f"evaluating {len(items)} song(s) in {len(groups)} processes")
    with ProcessPoolExecutor(len(groups), mp_context=mp.get_context("spawn")) as pool:
        futs = [pool.submit(_evaluate_items, items=g, threads=1, log=_worker_log, **kwargs)
                for g in groups]
        parts = [f.result() for f in futs]
    by_item: dict[Any, dict] = {}
    for g, rows in zip(groups, parts, strict=True):
        by_item.update(zip(g, rows, strict=True))
    return [by_item[i] for i in items]


def evaluate(
    checkpoint: str | Path,
    dataset: str | Path,
    songs: Sequence[str] | None = None,
    ddim_steps: int | None = None,
    no_residual: bool = False,
    video: bool = False,
    seed: int = 0,
    device: str = "cpu",
    use_ema: bool = True,
    oracle: str = "local",
    out_dir: str | Path | None = None,
    log: Callable[[str], None] | None = None,
    jobs: int = 1,
    batch: int = DEFAULT_BATCH_ROLLOUTS,
    split: str = ALL_SPLITS,
    n_act: int | None = None,
    temperature: float | None = None,
) -> dict:
    """Evaluates a trained run on the dataset's songs; writes eval.json and eval.md.

    Args:
        checkpoint: the run directory written by ``pandora train``.
        dataset: the shard store.
        songs: song ids (default: every song in the dataset).
        ddim_steps: DDIM steps (default: the checkpoint's).
        no_residual: assert the checkpoint predicts absolute actions (the residual ablation).
        video: also render ``<song>.mp4`` per song (policy rollout, with audio when possible).
        seed: DDIM noise seed.
        device: torch device for the policy.
        use_ema: evaluate the EMA weights (default) rather than the raw ones.
        oracle: reward oracle kind for the composite reward terms ("local", "none", "http").
        out_dir: output folder (default ``<checkpoint>/eval``).
        log: optional progress messages.
        jobs: worker processes, songs split between them (1: all in this process).
        batch: policy rollouts played in lock step with one batched DDIM call per chunk.
        split: evaluate the songs of this dataset split (train, val, test; all: every song).
        n_act: steps of each sampled chunk executed before the next is sampled (default: the
            checkpoint's Ta); fewer re-plan more often from fresher observations.
        temperature: scale of each chunk's initial DDIM noise (default: the checkpoint's, 0:
            the deterministic flow from the noise distribution's centre; 1: samples).

    Returns:
        The eval.json content.
    """
    say = log or (lambda _m: None)
    if jobs < 1 or batch < 1:
        raise PandoraError(f"--jobs {jobs} / batch {batch}: give positive numbers")
    policy = _inference(load_policy(checkpoint, use_ema=use_ema, device=device), n_act,
                        temperature)
    if no_residual and policy.config.residual:
        raise PandoraError(f"--no-residual: {checkpoint} was trained on residual targets; "
                           "evaluate an absolute-action run (train it with --no-residual)")
    steps = int(ddim_steps or policy.config.ddim_steps)
    items: list[int | str] = list(select_episodes(open_shards(dataset), songs, split))
    items += [s for s in (songs or []) if is_midi_source(s)]
    out = Path(out_dir) if out_dir is not None else Path(checkpoint) / EVAL_DIR
    kwargs = {"checkpoint": str(checkpoint), "dataset": str(dataset), "steps": steps,
              "seed": seed, "device": device, "use_ema": use_ema, "oracle": oracle,
              "video": video, "out": str(out), "lanes": batch, "n_act": policy.config.n_act,
              "temperature": policy.config.temperature}
    if jobs > 1 and len(items) > 1:
        rows = _evaluate_parallel(min(jobs, len(items)), items, kwargs, say)
    else:
        rows = _evaluate_items(items=items, log=say, **kwargs)
    result = {
        "checkpoint": str(checkpoint), "dataset": str(dataset), "ddim_steps": steps,
        "n_act": policy.config.n_act, "temperature": policy.config.temperature,
        "residual": policy.config.residual,
        "down_dims": list(policy.config.down_dims),
        "seed": seed, "songs": rows,
        "mean": {"policy": _mean(rows, "policy"), "nominal": _mean(rows, "nominal")},
    }
    with_expert = [r for r in rows if r.get("expert")]
    if with_expert:
        result["mean"]["expert"] = _mean(with_expert, "expert")
        result["mean"]["expert_songs"] = len(with_expert)
    write_json(out / "eval.json", result)
    write_text(out / "eval.md", markdown_table(result))
    return result


class _VideoRecorder:
    """Renders the policy rollout to MP4 (PyAV), with the performed notes as audio if possible."""

    _FPS_WIDTH, _FPS_HEIGHT = 640, 480

    def __init__(self, path: Path, env: SongEnv) -> None:
        self.path = path
        self.frames: list[np.ndarray] = []
        self.error: str | None = None
        del env

    def add(self, env: SongEnv) -> None:
        if self.error is not None:
            return
        try:
            self.frames.append(env.render(self._FPS_WIDTH, self._FPS_HEIGHT))
        except Exception as e:  # noqa: BLE001 - no GL context: report, don't fail the eval
            self.error = f"render failed ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa"

    def finish(self, record: StepRecord, dt: float) -> dict:
        if self.error is not None or not self.frames:
            return {"error": self.error or "no frames"}
        return write_video(self.path, self.frames, 1.0 / dt, record.key_states, record.sustain)


_AUDIO_RATE_HZ = 22050
_INT16_MAX = 32767


def write_video(path: Path, frames: Sequence[np.ndarray], fps: float,
                key_states: np.ndarray | None = None, sustain: np.ndarray | None = None) -> dict:
    """Writes RGB ``frames`` as an H.264 MP4 (PyAV) with the performed notes as AAC audio.

    The audio is the key-state roll rendered with the rewards' synthesiser (FluidSynth when
    available, else its numpy fallback); without it the video is silent.

    Returns:
        ``{"path", "frames", "fps", "audio"}`` (audio: the synth used, or None).
    """
    from fractions import Fraction

    import av

    from pandora_data.workdir import atomic_path

    audio, synth = None, None
    if key_states is not None:
        try:
            from .rewards.audio import render, roll_to_midi

            dur = len(frames) / fps
            pm = roll_to_midi(key_states, 1.0 / fps, sustain)
            audio, synth = render(pm, dur, sr=_AUDIO_RATE_HZ)
        except ImportError:
            audio = None
    h, w = frames[0].shape[:2]
    rate = Fraction(fps).limit_denominator(1000)
    with atomic_path(path) as tmp:
        with av.open(str(tmp), "w") as box:
            vs = box.add_stream("libx264", rate=rate)
            vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
            ast = box.add_stream("aac", rate=_AUDIO_RATE_HZ) if audio is not None else None
            for f in frames:
                for pkt in vs.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f),
                                                                format="rgb24")):
                    box.mux(pkt)
            for pkt in vs.encode():
                box.mux(pkt)
            if ast is not None:
                pcm = (np.clip(audio, -1, 1) * _INT16_MAX).astype(np.int16)[None, :]
                af = av.AudioFrame.from_ndarray(pcm, format="s16", layout="mono")
                af.sample_rate = _AUDIO_RATE_HZ
                for pkt in ast.encode(af):
                    box.mux(pkt)
                for pkt in ast.encode():
                    box.mux(pkt)
    return {"path": str(path), "frames": len(frames), "fps": fps, "audio": synth}
