"""Stage ``retarget``: human fingertip trajectories -> RoboPianist actions, checked in physics.

Inputs: ``trajectory.parquet`` and ``aligned.mid`` (align stage). Outputs: ``episode.parquet``
(exactly :data:`pandora_data.schema.EPISODE_COLUMNS`; its meta carries the replay figures) and
``retarget_extra.parquet`` (targets, IK fingertips and errors, joint positions, simulated
fingertips and keys, the commanded press schedule, per step). Options: the fields of
:class:`~pandora_data.robot.config.RetargetConfig` (``retarget.<field>``).

Two actions per step:

* ``action.nominal``: the expert plan open loop, before any closed-loop correction: the IK of the
  retargeted targets (pressing fingertips on their keys at the press depth, the others above the
  keys, the forearms planned against their servos) mapped to RoboPianist's action with the
  servo-lag feed-forward (:func:`pandora_data.robot.retargeter.plan_expert`), plus a
  feed-forward learnt over open-loop replays of it (``retarget.nominal_passes``,
  :func:`pandora_data.robot.retargeter.learn_nominal`; nothing reacts within a replay). The
  residual a policy learns (``action - action.nominal``) is the closed-loop correction only.
* ``action``: the corrected expert, the action actually applied in the best closed-loop replay
  (:func:`pandora_data.robot.retargeter.correct`,
  :class:`~pandora_data.robot.expert.ClosedLoopExpert`); replayed open loop it reproduces that
  replay's key states.

The plan (:mod:`pandora_data.robot.plan`): presses are commanded ``lead_steps`` before their goal
onset, the led steps only reaching ``lead_depth_m`` into the key (a key sounds near the bottom of
its travel only), and released ``hold_steps`` after the goal releases them (a key commanded up at
step t is already up after it). Holds that would keep a hand from leaping to its next onset are
released early (:func:`~pandora_data.robot.plan.release_for_jumps`), presses the IK cannot reach
are handed to the other hand's thumb or rolled (:func:`~pandora_data.robot.plan.hand_over`), else
dropped. Three plans compete in a first closed-loop pass each: the configured one, a held one
(``retarget.held_*``: holds to the goal release, only leaps over 12 cm cut) and one spliced from
the two (``retarget.splice_plans``: the held plan, letting go of a hold only where the
configured plan's pass played that hand's next onsets better). The closed-loop passes
(:mod:`pandora_data.robot.retargeter`, :mod:`pandora_data.robot.ilc`) then learn a feed-forward
from each pass's tracking errors; the kept pass is chosen by note-onset F1, then per-step F1
(never with more wrong onsets).

The report gives, for the kept pass (``replay``) and the nominal (``nominal_replay``),
RoboPianist's per-step precision/recall/F1, note-onset F1 and the key-down ``coverage`` of the
goal (:mod:`pandora_data.metrics`), and in ``coverage_causes`` where the rest of the goal's
key-down time goes (not fingered, not planned, let go by the plan, not followed by the physics:
:func:`pandora_data.metrics.coverage_losses`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import schema, tables
from pandora_data.config import config_params
from pandora_data.errors import StageError
from pandora_data.robot.config import RetargetConfig
from pandora_data.runner import StageContext, StageSpec

VERSION = 7  # bump when the stage's output changes for the same inputs and options
_FAR_MM = 5.0  # an IK error above this on a pressing finger: the target is out of reach
EXTRA_NAME = "retarget_extra.parquet"
_TRAJECTORY_COLUMNS = ("goal", "fingertips", "fingering", "key_of_finger")


def extra_path(ctx: StageContext) -> Path:
    return ctx.wd.root / EXTRA_NAME


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    return {"trajectory": ctx.wd.trajectory, "aligned_midi": ctx.wd.aligned_midi}


def config(ctx: StageContext) -> RetargetConfig:
    """The song's :class:`~pandora_data.robot.config.RetargetConfig` (``retarget.*`` options)."""
    return ctx.config(RetargetConfig)


def _params(ctx: StageContext) -> dict[str, Any]:
    return config_params(config(ctx))


def _outputs(ctx: StageContext) -> list[Path]:
    return [ctx.wd.episode, extra_path(ctx)]


def _fit_length(a: np.ndarray, n: int) -> np.ndarray:
    """Cuts or pads (repeating the last row) to n rows."""
    if len(a) >= n:
        return a[:n]
    return np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)])


def fingered_key_of_finger(fingering: np.ndarray, key_of_finger: np.ndarray) -> np.ndarray:
    """trajectory.parquet's key per finger where its fingering marks the finger pressing, else -1
    (the (T, 10) schedule the stage retargets)."""
    return np.where(np.asarray(fingering) > 0, np.asarray(key_of_finger), -1)


def _read_trajectory(ctx: StageContext, n: int) -> dict[str, np.ndarray]:
    """trajectory.parquet fitted to the episode's n steps (goal, fingertips, fingering, kof)."""
    wd = ctx.wd
    try:
        traj, _meta = tables.read_table(wd.trajectory)
    except Exception as e:  # noqa: BLE001 - pyarrow raises many types for bad files
        raise StageError(f"cannot read {wd.trajectory}: {e}; rerun the align stage") from e
    missing = [c for c in _TRAJECTORY_COLUMNS if c not in traj]
    if missing:
        raise StageError(f"{wd.trajectory} lacks column(s) {', '.join(missing)}; rerun align")
    if len(traj["goal"]) == 0:
        raise StageError(f"{wd.trajectory} has no steps; rerun align")
    fingering = _fit_length(np.asarray(traj["fingering"], np.float32), n)
    source = traj.get("source")
    return {
        "goal": _fit_length(np.asarray(traj["goal"], np.float32), n),
        "fingertips": _fit_length(np.asarray(traj["fingertips"], np.float64), n),
        "fingering": fingering,
        "kof": fingered_key_of_finger(fingering, _fit_length(np.asarray(traj["key_of_finger"]), n)),
        "source": _fit_length(np.asarray(source, np.int64), n) if source is not None else
        np.full((n, schema.NUM_FINGERS), schema.FINGERTIPS_PLANNER, np.int64),
    }


def run(ctx: StageContext) -> dict[str, Any]:
    from pandora_data.robot.retargeter import (
        Retargeter,
        correct,
        learn_nominal,
        plans,
        schedule_presses,
        spliced_plan,
    )

    cpu0 = time.process_time()
    cfg = config(ctx)
    rt = Retargeter(cfg, ctx.wd.aligned_midi, progress=ctx.progress)
    tr = _read_trajectory(ctx, rt.steps)
    sustain = tr["goal"][:, schema.NUM_KEYS]
    sched = schedule_presses(rt, tr["fingertips"], tr["kof"])
    candidates = plans(rt, tr["fingertips"], sched, sustain)
    kept = correct(rt, candidates, tr["goal"], log=ctx.log,
                   splice=lambda cut: spliced_plan(rt, tr["fingertips"], sched, sustain, cut))
    plan = kept.plan
    # Open loop: no closed-loop correction (learnt before the plan's first pass where that
    # pass started from it).
    nominal = plan.nominal or learn_nominal(rt, plan, log=ctx.log)
    report = _report(rt, sched, plan, kept, nominal)
    report["coverage_causes"] = _coverage_causes(tr, plan, kept, nominal)
    report["human_fidelity"] = _fidelity(tr, plan, kept)
    _write(ctx, tr, rt, plan, kept, nominal, report)
    # CPU time, not wall time: the per-core speed, whatever else the machine runs.
    cpu = time.process_time() - cpu0
    report["timings"]["cpu_s"] = round(cpu, 2)
    report["timings"]["cpu_s_per_music_s"] = round(
        cpu / (rt.steps * schema.CONTROL_TIMESTEP_S), 3)
    return report


def _fidelity(tr: dict, plan, kept) -> dict[str, Any] | None:
    """Human fingertips at their onsets and robot-vs-human while not pressing
    (:func:`pandora_data.robot.fidelity.human_fidelity`), from the video-measured samples only;
    None for a song with no video fingertips (the planner's are no human)."""
    from pandora_data.robot.fidelity import human_fidelity

    measured = tr["source"] == schema.FINGERTIPS_VIDEO
    if not measured.any():
        return None
    return human_fidelity(tr["fingertips"], {"sim": kept.replay.fingertips,
                                             "ik": plan.ik.achieved}, tr["kof"], measured=measured)


def _coverage_causes(tr: dict, plan, kept, nominal) -> dict[str, dict[str, float]]:
    """Where the goal's key-down time goes, for the kept pass and the nominal
    (:func:`pandora_data.metrics.coverage_losses`: the fingering, the kept plan's press
    schedule, the physics)."""
    from pandora_data.metrics import coverage_losses, schedule_keys

    goal = kept.replay.goal
    n = len(goal)
    fingered, planned = schedule_keys(tr["kof"][:n]), schedule_keys(plan.led[:n])
    return {name: coverage_losses(keys[:n], goal, fingered, planned)
            for name, keys in (("replay", kept.replay.key_states),
                               ("nominal_replay", nominal.key_states))}


def _write(ctx: StageContext, tr: dict, rt, plan, kept, nominal, report: dict) -> None:
    """episode.parquet (the shard columns) and retarget_extra.parquet (per-step diagnostics)."""
    rep, res = kept.replay, plan.ik
    n = len(tr["goal"])
    human = np.where(np.isnan(tr["fingertips"]), res.achieved, tr["fingertips"])  # no NaN
    ep = schema.empty_episode(n)
    ep["observation.state"] = rep.joints_before
    ep["observation.piano_state"] = rep.piano_before
    ep["observation.goal"] = rep.goal_window
    ep["observation.fingertips"] = human.astype(np.float32)
    ep["observation.fingertips_source"] = tr["source"]
    ep["observation.fingering"] = tr["fingering"]
    ep["action"] = kept.actions.astype(np.float32)
    ep["action.nominal"] = nominal.actions.astype(np.float32)
    tables.write_table(ctx.wd.episode, {c: ep[c] for c in schema.EPISODE_COLUMNS},
                       meta={"schema_version": schema.SCHEMA_VERSION,
                             "fps": schema.CONTROL_RATE_HZ, "song": ctx.song.id,
                             "replay": report["replay"],
                             "nominal_replay": report["nominal_replay"],
                             "coverage_causes": report["coverage_causes"]})
    tables.write_table(extra_path(ctx), {
        "frame_index": np.arange(n, dtype=np.int64),
        "targets": plan.targets.astype(np.float32),
        "ik_fingertips": res.achieved.astype(np.float32),
        "ik_error_m": res.error.astype(np.float32),
        "ik_joints": res.qpos[:, rt.ik.scene.qpos_of_state].astype(np.float32),
        "sim_fingertips": rep.fingertips,
        "sim_joints": rep.joints,
        "key_states": rep.key_states,
        "nominal_key_states": nominal.key_states,
        "led_key_of_finger": plan.led.astype(np.int64),
    }, meta={"best_pass": kept.best_pass})


def _report(rt, sched, plan, kept, nominal) -> dict[str, Any]:
    from pandora_data.robot.retargeter import max_spans, prf

    res, rep, tm = plan.ik, kept.replay, rt.timings
    err = res.error[~np.isnan(res.error)] * 1e3
    press_err = res.error[(sched.kof >= 0) & ~np.isnan(res.error)] * 1e3
    return {
        "frames": len(plan.targets),
        "replay": prf(rep.metrics),
        "nominal_replay": prf(nominal.metrics),
        "nominal_pass": nominal.best_pass,
        "nominal_passes": nominal.history,
        "ik_error_mm": _stats(err),
        "ik_error_press_mm": _stats(press_err),
        "ik_press_over_5mm": round(float((press_err > _FAR_MM).mean()), 4) if press_err.size
        else None,
        "max_hand_span_m": max_spans(sched.kof),
        "ik_iterations_per_frame": round(tm.ik_iters / max(tm.ik_frames, 1), 3),
        "presses_dropped": sched.dropped,
        "presses_handed_over": sched.handed_over,
        "chords_rolled": sched.rolled,
        "correction_passes": len(kept.history) - 1,
        "best_pass": kept.best_pass,
        "plan": kept.plan.name,
        "hold_steps_let_go_by_ik": kept.plan.holds_cut,
        "passes": kept.history,
        "onsets": int(rep.metrics["onsets"]),
        "onsets_hit": int(rep.metrics["onsets_hit"]),
        "onsets_wrong": int(rep.metrics["onsets_wrong"]),
        "timings": {"ik_s": round(tm.ik_s, 3), "replay_s": round(tm.replay_s, 3),
                    "closed_loop_s": round(tm.online_s, 3), "nominal_s": round(tm.nominal_s, 3),
                    "ik_frames_per_s": round(tm.ik_frames / tm.ik_s, 1) if tm.ik_s else None,
                    "replay_steps_per_s": round(rep.steps_per_s, 1)},
    }


def _stats(err_mm: np.ndarray) -> dict[str, float | None]:
    if not err_mm.size:
        return {"median": None, "p95": None}
    return {"median": round(float(np.median(err_mm)), 3),
            "p95": round(float(np.percentile(err_mm, 95)), 3)}


STAGE = StageSpec(
    name="retarget", run=run, inputs=_inputs, outputs=_outputs, params=_params, version=VERSION,
    code=tuple(f"pandora_data.robot.{m}" for m in (
        "action", "config", "env", "expert", "ik", "ilc", "plan", "retargeter", "scene",
        "schedule", "servo", "sim")) + ("pandora_data.metrics", "pandora_data.piano"))
