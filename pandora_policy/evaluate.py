"""Closed-loop evaluation in RoboPianist: policy rollouts vs the IK nominal, metrics and tables.

For each evaluated song (one shard episode carrying its aligned MIDI), two rollouts run in
RoboPianist's physics: the IK nominal alone (``action.nominal`` replayed open-loop) and the policy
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

from pandora_data.errors import PandoraError
from pandora_data.metrics import onset_f1, robopianist_prf
from pandora_data.workdir import write_json, write_text

from .data import ALL_SPLITS, FINGERTIPS, NOMINAL, open_shards, split_pool
from .env import ResidualActions, SongEnv, StepRecord, episode_midi, temp_midi_dir
from .policy import DiffusionPolicy, load_policy

METRICS = ("precision", "recall", "f1", "onset_f1")
_METRIC_TITLES = {"precision": "Precision", "recall": "Recall", "f1": "F1",
                  "onset_f1": "Onset F1"}
NOMINAL_NAME = "IK nominal"
POLICY_NAME = "Residual DDIM policy"
ABSOLUTE_POLICY_NAME = "DDIM policy (absolute)"
EVAL_DIR = "eval"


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
    residual = policy.config.residual if policy is not None else True
    actions = ResidualActions(nominal, residual)
    gen = generator if generator is not None else torch.Generator().manual_seed(seed)
    obs = env.reset()
    n = env.num_steps
    h = policy.config.horizons if policy is not None else None
    history: deque[dict[str, np.ndarray]] = deque(maxlen=h.n_obs if h else 1)
    chunk: np.ndarray | None = None
    ci, chunks, policy_s = 0, 0, 0.0
    t0 = time.perf_counter()
    for t in range(n):
        if policy is None:
            a = actions.nominal_at(t)
        else:
            frame = dict(obs)
            if policy.config.use_fingertips:
                if human_fingertips is None:
                    raise PandoraError("this policy needs observation.fingertips in the episode")
                frame[FINGERTIPS] = human_fingertips[min(t, len(human_fingertips) - 1)]
            history.append(frame)
            if chunk is None or ci >= h.n_act:
                window = list(history)
                window = [window[0]] * (h.n_obs - len(window)) + window  # pad like training
                frames = {k: np.stack([f[k] for f in window]) for k in window[-1]}
                ts = time.perf_counter()
                cond = policy.cond_from_frames(frames)
                y = policy.sample_normalized(cond, ddim_steps, eta, gen)[0].float().cpu().numpy()
                pred = policy.normalizer.features["target"].unnormalize(y)
                policy_s += time.perf_counter() - ts
                if on_chunk is not None:
                    on_chunk(cond, y)
                chunk = pred[h.n_obs - 1 : h.n_obs - 1 + h.n_act]
                ci, chunks = 0, chunks + 1
            a = actions(t, chunk[ci])
            ci += 1
        obs, done = env.step(a)
        if on_frame is not None:
            on_frame(env)
        if done:
            break
    wall = time.perf_counter() - t0
    rec = env.record()
    return RolloutResult(rec, metrics_of(rec), len(rec.key_states), wall, policy_s, chunks)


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
    from pandora_data.manifest import ROBOPIANIST_SCHEME

    return song.startswith(ROBOPIANIST_SCHEME) or song.lower().split("?")[0].endswith(
        (".mid", ".midi"))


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
        raise PandoraError(f"--songs: {', '.join(missing)} not in {where}; it has "
                           f"{', '.join(first)} (or give a MIDI path/URL to plan it)")
    return [first[s] for s in songs if s in first]


def planned_episode(midi: str, workdir: Path) -> tuple[str, dict[str, np.ndarray], Path]:
    """(song id, episode columns, aligned MIDI) of a song with no episode in the dataset.

    The MIDI-only planner and the IK retargeting of ``pandora-data`` give its nominal, through the
    same stage code (fetch, align, retarget) that builds datasets.
    """
    from pandora_data import runner
    from pandora_data.manifest import ROBOPIANIST_SCHEME, Song, single
    from pandora_data.tables import read_table
    from pandora_data.workdir import SongDir

    if midi.startswith(ROBOPIANIST_SCHEME):
        stem = Path(midi[len(ROBOPIANIST_SCHEME):]).stem
        song = Song(id="".join(c if c.isalnum() else "-" for c in stem.lower()).strip("-"), midi=midi)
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
    lines = [f"Mean over {len(result['songs'])} song(s), DDIM {result['ddim_steps']} steps.", "",
             head, sep, row(NOMINAL_NAME, mean["nominal"]), row(policy_name, mean["policy"]), ""]
    lines += ["| Song | Method | " + " | ".join(_METRIC_TITLES[m] for m in METRICS) + " |",
              "|---|---|" + "---:|" * len(METRICS)]
    for s in result["songs"]:
        for name, key in ((NOMINAL_NAME, "nominal"), (policy_name, "policy")):
            lines.append(f"| {s['song']} | {name} | "
                         + " | ".join(f"{s[key][m]:.3f}" for m in METRICS) + " |")
    return "\n".join(lines) + "\n"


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
    split: str = ALL_SPLITS,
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
        split: evaluate the songs of this dataset split (train, val, test; all: every song).

    Returns:
        The eval.json content.
    """
    say = log or (lambda _m: None)
    policy = load_policy(checkpoint, use_ema=use_ema, device=device)
    if no_residual and policy.config.residual:
        raise PandoraError(f"--no-residual: {checkpoint} was trained on residual targets; "
                           "evaluate an absolute-action run (train it with --no-residual)")
    steps = int(ddim_steps or policy.config.ddim_steps)
    reader = open_shards(dataset)
    episodes = select_episodes(reader, songs, split)
    out = Path(out_dir) if out_dir is not None else Path(checkpoint) / EVAL_DIR
    rows = []
    with temp_midi_dir() as tmp:
        for item in list(episodes) + [s for s in (songs or []) if is_midi_source(s)]:
            if isinstance(item, str):
                say(f"{item}: no episode in the dataset; planning its nominal (MIDI-only planner)")
                song, frames, midi = planned_episode(item, Path(tmp) / "planned")
                i = None
                env = SongEnv(midi)
            else:
                i = item
                meta = reader.episode_meta(i)
                song = meta["song_id"]
                frames = reader.episode(i)
                env = SongEnv(episode_midi(meta, tmp))
            nominal = frames[NOMINAL]
            human = frames.get(FINGERTIPS)
            say(f"{song}: nominal rollout ({env.num_steps} steps)")
            base = rollout(env, nominal)
            say(f"{song}: policy rollout, DDIM {steps} steps")
            recorder = _VideoRecorder(out / f"{song}.mp4", env) if video else None
            pol = rollout(env, nominal, policy, human, steps, seed=seed,
                          on_frame=recorder.add if recorder else None)
            row: dict[str, Any] = {
                "song": song, "episode": i, "steps": pol.steps,
                "policy": pol.metrics, "nominal": base.metrics,
                "timing": {"policy_rollout_s": pol.wall_s, "policy_sampling_s": pol.policy_s,
                           "chunks": pol.chunks, "nominal_rollout_s": base.wall_s,
                           "ms_per_chunk": 1e3 * pol.policy_s / max(pol.chunks, 1)},
            }
            if recorder is not None:
                row["video"] = recorder.finish(pol.record, env.control_timestep)
            rewards = {}
            for key, res in (("policy", pol), ("nominal", base)):
                terms = _reward_terms(res.record, human, env.control_timestep, song, oracle)
                if terms is not None:
                    rewards[key] = terms
            if rewards:
                row["rewards"] = rewards
            rows.append(row)
    result = {
        "checkpoint": str(checkpoint), "dataset": str(dataset), "ddim_steps": steps,
        "residual": policy.config.residual, "down_dims": list(policy.config.down_dims),
        "seed": seed, "songs": rows,
        "mean": {"policy": _mean(rows, "policy"), "nominal": _mean(rows, "nominal")},
    }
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
