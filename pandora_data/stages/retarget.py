"""Stage ``retarget``: human fingertip trajectories -> RoboPianist actions, checked in physics.

Inputs: ``trajectory.parquet`` and ``aligned.mid`` (align stage). Outputs: ``episode.parquet``
(exactly :data:`pandora_data.schema.EPISODE_COLUMNS`) and ``retarget_extra.parquet`` (targets, IK
fingertips and errors, joint positions, simulated fingertips and keys, per step).

Two actions per step:

* ``action.nominal``: IK on the raw human fingertips (only scaled to the robot hand), mapped to
  RoboPianist's action with the servo-lag feed-forward. No knowledge of the piano's physics.
* ``action``: the corrected expert. Playing fingertips go exactly onto their keys at
  ``retarget.press_depth_m`` below the key top, one step early (keys go down about a step after
  the finger is commanded), the others ``retarget.clearance_m`` above the keys. Then
  ``retarget.correction_passes`` closed-loop passes replay the action in RoboPianist's physics and,
  where a goal onset was missed, press that finger deeper and earlier; where a key went down
  that should not, lift the finger nearest to it. The best pass (note-onset F1) is kept.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import schema, tables
from pandora_data.errors import StageError
from pandora_data.runner import StageContext, StageSpec

_DEFAULT_PRESS_DEPTH_M = 0.01
_DEFAULT_CLEARANCE_M = 0.015
_DEFAULT_PASSES = 3
_DEFAULT_LEAD_STEPS = 1
_DEEPER_M = 0.005  # per pass, extra depth for a finger that missed its note
_MAX_EXTRA_DEPTH_M = 0.005
_LIFT_M = 0.01  # per pass, extra height for a finger that pressed a wrong key
_RELEASE_M = 0.006  # above the key top between two strikes of the same key
_ONSET_TOLERANCE_STEPS = 1
_ILC_GAIN = 0.8
_ILC_SHIFT = 1
EXTRA_NAME = "retarget_extra.parquet"
_TRAJECTORY_COLUMNS = ("goal", "fingertips", "fingering", "key_of_finger")


def extra_path(ctx: StageContext) -> Path:
    return ctx.wd.root / EXTRA_NAME


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    return {"trajectory": ctx.wd.trajectory, "aligned_midi": ctx.wd.aligned_midi}


def _params(ctx: StageContext) -> dict[str, Any]:
    return {
        "press_depth_m": float(ctx.opt("retarget.press_depth_m", _DEFAULT_PRESS_DEPTH_M)),
        "clearance_m": float(ctx.opt("retarget.clearance_m", _DEFAULT_CLEARANCE_M)),
        "correction_passes": int(ctx.opt("retarget.correction_passes", _DEFAULT_PASSES)),
        "hand_scale": float(ctx.opt("retarget.hand_scale", 1.0)),
        "lead_steps": int(ctx.opt("retarget.lead_steps", _DEFAULT_LEAD_STEPS)),
        "min_hand_gap_m": float(ctx.opt("retarget.min_hand_gap_m", 0.12)),
    }


def _outputs(ctx: StageContext) -> list[Path]:
    return [ctx.wd.episode, extra_path(ctx)]


def _fit_length(a: np.ndarray, n: int) -> np.ndarray:
    """Cuts or pads (repeating the last row) to n rows."""
    if len(a) >= n:
        return a[:n]
    return np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)])


def _led(key_of_finger: np.ndarray, lead: int) -> np.ndarray:
    """Each finger's press schedule shifted ``lead`` steps earlier (gaps between presses kept)."""
    if lead <= 0:
        return key_of_finger.copy()
    out = np.full_like(key_of_finger, -1)
    out[:-lead] = key_of_finger[lead:]
    return out


def _prf4(m: dict) -> dict[str, float]:
    return {k: round(float(m[k]), 4) for k in ("precision", "recall", "f1", "onset_f1")}


class _Retargeter:
    """IK + action mapping + replay for one song, shared by the nominal and corrected passes."""

    def __init__(self, params: dict[str, Any], midi: Path, ctx: StageContext):
        from pandora_data.robot.env import make_env
        from pandora_data.robot.ik import HandsIK, IKOptions

        self.params = params
        self.midi = midi
        self.ctx = ctx
        self.ik = HandsIK(IKOptions(press_depth_m=params["press_depth_m"],
                                    clearance_m=params["clearance_m"],
                                    hand_scale=params["hand_scale"],
                                    min_hand_gap_m=params["min_hand_gap_m"]))
        self.env = make_env(midi)
        self.ik_s = 0.0
        self.replay_s = 0.0
        self.ik_frames = 0
        self.ik_iters = 0

    def actions(self, targets: np.ndarray, sustain: np.ndarray, desc: str):
        from pandora_data.robot.action import lead_compensate, qpos_to_action

        n = len(targets)
        self.ctx.progress(desc, n, 0)
        t0 = time.perf_counter()
        res = self.ik.solve_trajectory(targets, progress=None)
        self.ctx.progress(desc, n, n)
        self.ik_s += time.perf_counter() - t0
        self.ik_frames += n
        self.ik_iters += int(res.iterations.sum())
        act = lead_compensate(qpos_to_action(res.qpos, sustain), schema.CONTROL_TIMESTEP_S)
        return act, res

    def replay(self, actions: np.ndarray):
        from pandora_data.robot.env import replay

        t0 = time.perf_counter()
        rep = replay(actions, self.midi, env=self.env)
        self.replay_s += time.perf_counter() - t0
        return rep


def _correct(depth: np.ndarray, lift: np.ndarray, kof: np.ndarray, rep, goal: np.ndarray,
             lead: np.ndarray) -> int:
    """Updates per-step depth / lift / lead from one replay; returns how many notes were missed."""
    from pandora_data.metrics import _onsets

    true = goal[:, :schema.NUM_KEYS] > 0.5
    pred = rep.key_states
    n = len(pred)
    key_down = np.zeros_like(pred)
    key_down[_onsets(pred)[:, 0], _onsets(pred)[:, 1]] = True
    missed = 0
    for t, k in _onsets(true):
        lo, hi = max(t - _ONSET_TOLERANCE_STEPS, 0), min(t + _ONSET_TOLERANCE_STEPS + 1, n)
        if key_down[lo:hi, k].any():
            continue
        missed += 1
        fingers = np.nonzero(kof[t] == k)[0]
        end = t
        while end < n and true[end, k]:
            end += 1
        for f in fingers:
            depth[t:end, f] = np.minimum(depth[t:end, f] + _DEEPER_M,
                                         depth[t:end, f].min() + _MAX_EXTRA_DEPTH_M)
            lead[t, f] += 1
    # Wrong keys: lift the finger whose simulated tip was nearest that key.
    from pandora_data.piano import geometry

    g = geometry()
    for t, k in _onsets(pred):
        if true[max(t - 1, 0):t + 2, k].any():
            continue
        d = np.linalg.norm(rep.fingertips[t, :, :2] - g.center[k, :2], axis=1)
        f = int(np.argmin(d))
        if kof[t, f] != k:
            lift[max(t - 1, 0):t + 1, f] += _LIFT_M
    return missed


def _expert_targets(ik_mod, fingertips, kof, depth, lift, lead, params):
    """Robot targets for the corrected expert: led press schedule, releases, per-note leads."""
    base = params["lead_steps"]
    led = _led(kof, base)
    depth = _led_values(depth, base)
    # Notes that still came late get their press started earlier, one step per miss.
    for t, f in np.argwhere(lead > 0):
        key = kof[t, f]
        for d in range(base + 1, base + int(lead[t, f]) + 1):
            s = t - d
            if s < 0 or led[s, f] >= 0 or (s > 0 and led[s - 1, f] == key):
                break
            led[s, f] = key
            depth[s, f] = depth[s + 1, f]
    targets = ik_mod.robot_targets(fingertips, led, press_depth_m=depth,
                                   clearance_m=params["clearance_m"],
                                   hand_scale=params["hand_scale"])
    hover = led < 0
    targets[..., 2] += np.where(hover, lift, 0.0)
    # A re-struck key: in the one-step gap lift just off the key instead of flying to hover.
    from pandora_data.piano import geometry

    g = geometry()
    prev = np.full_like(led, -1)
    prev[1:] = led[:-1]
    nxt = np.full_like(led, -1)
    nxt[:-1] = led[1:]
    gap = hover & (prev >= 0) & (prev == nxt)
    for t, f in np.argwhere(gap):
        k = prev[t, f]
        targets[t, f] = g.press_point(int(k))
        targets[t, f, 2] = g.top_z[k] + _RELEASE_M
    return targets, led


def _led_values(values: np.ndarray, lead: int) -> np.ndarray:
    if lead <= 0:
        return values.copy()
    out = np.repeat(values[-1:], len(values), axis=0)
    out[:-lead] = values[lead:]
    return out


def _arm_actions() -> np.ndarray:
    """Action indices of the slow, contact-free servos: forearm tx, ty and wrist, both hands."""
    per_hand = np.array([0, 1, 20, 21])  # A_WRJ2, A_WRJ1, forearm_tx, forearm_ty
    return np.concatenate([per_hand, per_hand + schema.HAND_ACTIONS])


def _with_ilc(act: np.ndarray, ilc: np.ndarray) -> np.ndarray:
    from pandora_data.robot.action import _action_map
    from pandora_data.robot.scene import hands_scene

    _, lo, hi = _action_map(hands_scene())
    out = act.astype(np.float64) + ilc
    out[:, :-1] = np.clip(out[:, :-1], lo, hi)
    return out.astype(np.float32)


def _update_ilc(ilc: np.ndarray, ik_qpos: np.ndarray, sim_joints: np.ndarray, scene) -> None:
    """Iterative learning control on the arm servos: add the tracking error seen in replay.

    The error of step t shows after the servo's lag, so it is applied ``_ILC_SHIFT`` steps
    earlier; fingers are left out (their offset against a key is the press force we want).
    """
    idx = _arm_actions()
    want = ik_qpos[:, scene.qpos_of_state]  # (T, 52) in robopianist's joints_pos order
    m = len(sim_joints)
    # joints_pos order per hand: WRJ2, WRJ1, ..., forearm_tx, forearm_ty
    cols = np.array([0, 1, 24, 25, 26, 27, 50, 51])
    err = want[:m, cols] - sim_joints[:, cols]
    shifted = np.zeros_like(err)
    shifted[:m - _ILC_SHIFT] = err[_ILC_SHIFT:]
    ilc[:m, idx] += _ILC_GAIN * shifted


def run(ctx: StageContext) -> dict[str, Any]:
    from pandora_data.robot import ik as ik_mod

    params = _params(ctx)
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
    rt = _Retargeter(params, wd.aligned_midi, ctx)
    n = len(rt.env.task._notes)  # RoboPianist's episode length for aligned.mid
    goal = _fit_length(np.asarray(traj["goal"], np.float32), n)
    fingertips = _fit_length(np.asarray(traj["fingertips"], np.float64), n)
    fingering = _fit_length(np.asarray(traj["fingering"], np.float32), n)
    kof = np.where(fingering > 0, _fit_length(np.asarray(traj["key_of_finger"]), n), -1)
    sustain = goal[:, schema.NUM_KEYS]

    # Nominal: raw human targets (scaled), no press / clearance correction.
    nominal_targets = ik_mod.robot_targets(fingertips, np.full_like(kof, -1),
                                           clearance_m=-np.inf, hand_scale=params["hand_scale"])
    nominal, _ = rt.actions(nominal_targets, sustain, "retarget nominal IK")
    nominal_rep = rt.replay(nominal)

    depth = np.full(kof.shape, params["press_depth_m"])
    lift = np.zeros(kof.shape)
    lead = np.zeros(kof.shape, dtype=np.int64)
    best = None
    history = []
    ilc = np.zeros((n, schema.ACTION_DIM))
    for p in range(params["correction_passes"] + 1):
        targets, _led_kof = _expert_targets(ik_mod, fingertips, kof, depth.copy(), lift, lead,
                                            params)
        act, res = rt.actions(targets, sustain, f"retarget expert pass {p}")
        act = _with_ilc(act, ilc)
        rep = rt.replay(act)
        history.append(_prf4(rep.metrics))
        ctx.log(f"retarget pass {p}: onset F1 {rep.metrics['onset_f1']:.3f}, "
                f"F1 {rep.metrics['f1']:.3f}")
        if best is None or rep.metrics["onset_f1"] > best[2].metrics["onset_f1"]:
            best = (act, res, rep, targets, p)
        if rep.metrics["onset_f1"] >= 1.0 or p == params["correction_passes"]:
            break
        _correct(depth, lift, kof, rep, goal, lead)
        _update_ilc(ilc, res.qpos, rep.joints, rt.ik.scene)
    act, res, rep, targets, best_pass = best

    human = np.where(np.isnan(fingertips), res.achieved, fingertips)  # episode has no NaN
    ep = schema.empty_episode(n)
    ep["observation.state"] = rep.joints_before
    ep["observation.piano_state"] = rep.piano_before
    ep["observation.goal"] = rep.goal_window
    ep["observation.fingertips"] = human.astype(np.float32)
    ep["observation.fingering"] = fingering
    ep["action"] = act.astype(np.float32)
    ep["action.nominal"] = nominal.astype(np.float32)
    tables.write_table(wd.episode, {c: ep[c] for c in schema.EPISODE_COLUMNS},
                       meta={"schema_version": schema.SCHEMA_VERSION,
                             "fps": schema.CONTROL_RATE_HZ, "song": ctx.song.id})
    scene_state = res.qpos[:, rt.ik.scene.qpos_of_state].astype(np.float32)
    tables.write_table(extra_path(ctx), {
        "frame_index": np.arange(n, dtype=np.int64),
        "targets": targets.astype(np.float32),
        "ik_fingertips": res.achieved.astype(np.float32),
        "ik_error_m": res.error.astype(np.float32),
        "ik_joints": scene_state,
        "sim_fingertips": rep.fingertips,
        "sim_joints": rep.joints,
        "key_states": rep.key_states,
        "nominal_key_states": nominal_rep.key_states,
    }, meta={"best_pass": best_pass})

    err = res.error[~np.isnan(res.error)] * 1e3
    frames = rt.ik_frames
    return {
        "frames": n,
        "replay": _prf4(rep.metrics),
        "nominal_replay": _prf4(nominal_rep.metrics),
        "ik_error_mm": {"median": round(float(np.median(err)), 3) if err.size else None,
                        "p95": round(float(np.percentile(err, 95)), 3) if err.size else None},
        "ik_iterations_per_frame": round(rt.ik_iters / max(frames, 1), 3),
        "correction_passes": len(history) - 1,
        "best_pass": best_pass,
        "passes": history,
        "onsets": int(rep.metrics["onsets"]),
        "onsets_hit": int(rep.metrics["onsets_hit"]),
        "timings": {"ik_s": round(rt.ik_s, 3), "replay_s": round(rt.replay_s, 3),
                    "ik_frames_per_s": round(frames / rt.ik_s, 1) if rt.ik_s else None,
                    "replay_steps_per_s": round(rep.steps_per_s, 1)},
    }


STAGE = StageSpec(name="retarget", run=run, inputs=_inputs, outputs=_outputs, params=_params)
