"""Stage ``retarget``: human fingertip trajectories -> RoboPianist actions, checked in physics.

Inputs: ``trajectory.parquet`` and ``aligned.mid`` (align stage). Outputs: ``episode.parquet``
(exactly :data:`pandora_data.schema.EPISODE_COLUMNS`) and ``retarget_extra.parquet`` (targets, IK
fingertips and errors, joint positions, simulated fingertips and keys, per step).

Two actions per step:

* ``action.nominal``: IK on the raw human fingertips (only scaled to the robot hand), mapped to
  RoboPianist's action with the servo-lag feed-forward. No knowledge of the piano's physics.
* ``action``: the corrected expert, the action actually applied in a closed-loop replay.
  Playing fingertips go exactly onto their keys at ``retarget.press_depth_m`` below the key top,
  one step early (keys go down about a step after the finger is commanded), the others
  ``retarget.clearance_m`` above the keys, with the IK holding their PIP/DIP joints and tips
  above the key tops as hard constraints and weighting their targets by
  ``retarget.hover_weight``. A finger waits above its key for a few steps before pressing it
  and lifts straight off after. Holds that would keep a hand from leaping to its next onset
  are released early (:func:`release_for_jumps`), and presses the IK cannot reach
  (``retarget.drop_mm``) are dropped instead of spreading their error over the hand. The
  feed-forward starts from RoboPianist's zero pose. While a hand presses nothing, its forearm
  is held where the IK puts it ``retarget.forearm_lead_steps`` steps later
  (:func:`preposition_forearm`), so the lagging slides start a leap as soon as the hand is free.
  During the replay (:class:`_Expert`, RoboPianist ``replay``'s controller hook) each step adds an
  integral term on the forearm slides (``retarget.forearm_ki``) and re-solves the IK of the step
  when the physics showed a finger touching a key it must not play (lift it, or nudge a pressing
  finger off its neighbour) or a key late going down (press deeper). Between the
  ``retarget.correction_passes`` passes, missed onsets are pressed deeper and earlier and the
  fingers that struck wrong keys (known from the contacts) are lifted there. The best pass by
  note-onset F1 is kept; replaying its ``action`` open loop reproduces its key states.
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
_DEFAULT_CLEARANCE_M = 0.03  # hovering fingertips this far above the keys under them
_DEFAULT_PASSES = 2
_DEFAULT_MIN_HAND_GAP_M = 0.155  # forearm meshes are ~15 cm wide: closer, they collide
_DEFAULT_HOVER_WEIGHT = 0.2
# Weight of the servo lead in the forearm path plan (see plan_forearm). Off by default: on
# nocturne its effect (+-0.05 onset F1) was within the run-to-run spread of small changes.
_FOREARM_EFFORT = 0.0
# While a hand is free, its forearm heads for where the IK puts it this many steps later (see
# preposition_forearm). Nocturne onset F1 at 0 correction passes: 0.350 (off), 0.353 (2),
# 0.402 (3), 0.406 (4), 0.348 (6); twinkle 0.943 at 3 and 4. (Shifting all forearm commands
# k steps earlier instead cost twinkle 0.02-0.10: the feed-forward already covers the lag.)
_FOREARM_LEAD_STEPS = 4
_HOLD_W = 0.3
_TRANSPORT_SPEED = 0.6  # m/s of forearm travel the press schedule leaves time for
_JUMP_M = 0.06  # a hand's onset this far (y, centroids) from the keys it holds is a leap
_MIN_HOLD_STEPS = 2
_APPROACH_STEPS = 3  # a finger hovers over its key this many steps before pressing it
_APPROACH_M = 0.02  # ... this far above the key top
_LIFT_STEPS = 1
_DROP_MM = 8.0  # a press whose IK error stays above this is dropped (see _drop_unreachable)
_DROP_CHECK_STEPS = 2
_FREE_W = 0.01  # IK weight of a hovering fingertip's target (pressing ones: 1)
_DEFAULT_LEAD_STEPS = 1
_DEFAULT_FOREARM_KI = 0.3  # per step, share of the forearm's tracking error added to its command
_MAX_INTEGRAL_M = 0.03
_DEEPER_M = 0.004  # per pass, extra depth for a finger that missed its note
_MAX_EXTRA_DEPTH_M = 0.008
_MAX_LEAD = 2
_LIFT_M = 0.015  # per pass, extra height for a finger that pressed a wrong key
_LIFT_BEFORE_STEPS = 2  # ... starting this many steps before the wrong press
_SHIFT_M = 0.003  # per pass, y nudge of a pressing finger off a neighbouring key
_ONLINE_LIFT_M = 0.02  # within a pass: lift a finger touching a key it must not play
_ONLINE_SHIFT_M = 0.003
_ONLINE_DEEPER_M = 0.004  # within a pass: press deeper while the key is not yet down
_RELEASE_M = 0.006  # above the key top between two strikes of the same key
_ONSET_TOLERANCE_STEPS = 1
_FAR_MM = 5.0  # an IK error above this on a pressing finger: the target is out of reach
_FOREARM_ACTIONS = np.array([20, 21, 42, 43])  # forearm_tx, forearm_ty of each hand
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
        "forearm_ki": float(ctx.opt("retarget.forearm_ki", _DEFAULT_FOREARM_KI)),
        "min_hand_gap_m": float(ctx.opt("retarget.min_hand_gap_m", _DEFAULT_MIN_HAND_GAP_M)),
        "hover_weight": float(ctx.opt("retarget.hover_weight", _DEFAULT_HOVER_WEIGHT)),
        "forearm_effort": float(ctx.opt("retarget.forearm_effort", _FOREARM_EFFORT)),
        "transport_speed": float(ctx.opt("retarget.transport_speed", _TRANSPORT_SPEED)),
        "drop_mm": float(ctx.opt("retarget.drop_mm", _DROP_MM)),
        "forearm_lead_steps": int(ctx.opt("retarget.forearm_lead_steps", _FOREARM_LEAD_STEPS)),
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
        s = self.ik.scene
        self._forearm_qpos = [np.array([s.tx_qpos[h], s.joint_qpos(s.joint_names[h][-1])])
                              for h in range(2)]
        self.ik_s = 0.0
        self.replay_s = 0.0
        self.ik_frames = 0
        self.ik_iters = 0
        self.online_s = 0.0

    def actions(self, targets: np.ndarray, sustain: np.ndarray, desc: str,
                clear: np.ndarray | None = None, weights: np.ndarray | None = None,
                plan_forearm_for: np.ndarray | None = None, forearm_lead: int = 0):
        """IK of ``targets`` and its RoboPianist actions.

        With ``plan_forearm_for`` (the led press schedule), the IK is solved again with the
        forearms held on the path of :func:`plan_forearm` (their servos can follow it) and/or,
        with ``forearm_lead`` > 0, of :func:`preposition_forearm`, the fingers and wrist making
        up the difference.
        """
        from pandora_data.robot.action import actuator_lags, lead_compensate, qpos_to_action

        n = len(targets)
        self.ctx.progress(desc, n, 0)
        t0 = time.perf_counter()
        res = self.ik.solve_trajectory(targets, clear=clear, weights=weights)
        if plan_forearm_for is not None and self.params["forearm_effort"] > 0:
            self.ik_frames += n
            self.ik_iters += int(res.iterations.sum())
            tau1, tau2 = actuator_lags(self.ik.scene)
            lags = (tau1[_FOREARM_ACTIONS].reshape(2, 2), tau2[_FOREARM_ACTIONS].reshape(2, 2))
            fixed = plan_forearm(res.qpos, plan_forearm_for, self._forearm_qpos, lags,
                                 schema.CONTROL_TIMESTEP_S, self.params["forearm_effort"])
            res = self.ik.solve_trajectory(targets, clear=clear, weights=weights, fixed=fixed)
        if plan_forearm_for is not None and forearm_lead > 0:
            self.ik_frames += n
            self.ik_iters += int(res.iterations.sum())
            fixed = preposition_forearm(res.qpos, plan_forearm_for, self._forearm_qpos,
                                        forearm_lead)
            res = self.ik.solve_trajectory(targets, clear=clear, weights=weights, fixed=fixed)
        self.ctx.progress(desc, n, n)
        self.ik_s += time.perf_counter() - t0
        self.ik_frames += n
        self.ik_iters += int(res.iterations.sum())
        # The episode starts from RoboPianist's zero pose: the feed-forward sees that first
        # sample, so the first steps are commanded hard enough to get there in time.
        start = qpos_to_action(np.zeros(self.ik.scene.model.nq), sustain[:1])[None]
        act = np.concatenate([start, qpos_to_action(res.qpos, sustain)])
        act = lead_compensate(act, schema.CONTROL_TIMESTEP_S)[1:]
        return act, res

    def replay(self, actions: np.ndarray, controller=None):
        from pandora_data.robot.env import replay

        t0 = time.perf_counter()
        rep = replay(actions, self.midi, env=self.env, controller=controller)
        self.replay_s += time.perf_counter() - t0
        return rep


def _expert_targets(ik_mod, fingertips, kof, depth, lift, lead, shift, params):
    """Robot targets for the corrected expert: led press schedule, releases, per-note leads.

    Args:
        depth: (T, 10) press depth below the key top per step and finger (m).
        lift: (T, 10) extra height for a hovering finger (m), learnt from wrong presses.
        lead: (T, 10) extra steps of lead for the press that starts at that step.
        shift: (T, 10) y offset of a pressing finger (m), away from a neighbour it brushed.

    Returns:
        (targets (T, 10, 3), led key_of_finger (T, 10)).
    """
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
    led = release_for_jumps(led, params["transport_speed"])
    targets = ik_mod.robot_targets(fingertips, led, press_depth_m=depth,
                                   clearance_m=params["clearance_m"],
                                   hand_scale=params["hand_scale"])
    hover = led < 0
    targets[..., 2] += np.where(hover, lift, 0.0)
    targets[..., 1] += np.where(hover, 0.0, shift)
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
    guided = _approach_and_lift(targets, led, g)
    return targets, led, guided


def _approach_and_lift(targets: np.ndarray, led: np.ndarray, g) -> np.ndarray:
    """Hovering fingers wait above the key they press next, and leave a key straight upward.

    A hovering finger's own target (the human's, or the planner's) may lie anywhere; a finger
    that reaches its key sideways in the last step arrives late or strikes a neighbour. For
    ``_APPROACH_STEPS`` steps before each press the finger's target is its key's press point
    at ``_APPROACH_M`` above the key top, and for ``_LIFT_STEPS`` after a release it lifts above
    the key it left. Edits ``targets`` in place.

    Returns:
        (T, 10) bool, the steps and fingers whose target was set here.
    """
    n = len(led)
    guided = np.zeros(led.shape, dtype=bool)
    press = np.stack([g.press_point(int(i)) for i in range(len(g.top_z))])
    prev = np.full_like(led, -1)
    prev[1:] = led[:-1]
    for t, f in np.argwhere((led >= 0) & (led != prev)):
        k = led[t, f]
        for s in range(t - 1, max(t - 1 - _APPROACH_STEPS, -1), -1):
            if led[s, f] >= 0 or guided[s, f]:
                break
            targets[s, f, :2] = press[k, :2]
            targets[s, f, 2] = max(targets[s, f, 2], g.top_z[k] + _APPROACH_M) \
                if not np.isnan(targets[s, f, 2]) else g.top_z[k] + _APPROACH_M
            guided[s, f] = True
    nxt = np.full_like(led, -1)
    nxt[:-1] = led[1:]
    for t, f in np.argwhere((led >= 0) & (nxt < 0)):
        k = led[t, f]
        for s in range(t + 1, min(t + 1 + _LIFT_STEPS, n)):
            if led[s, f] >= 0 or guided[s, f]:
                break
            targets[s, f, :2] = press[k, :2]
            targets[s, f, 2] = g.top_z[k] + _APPROACH_M
            guided[s, f] = True
    return guided


def plan_forearm(q_ik: np.ndarray, led: np.ndarray, tx_ty_qpos: list[np.ndarray],
                 lags: tuple[np.ndarray, np.ndarray], dt: float,
                 effort: float = _FOREARM_EFFORT) -> np.ndarray:
    """Forearm paths the servos can follow, anticipating the hand's jumps.

    The forearm slides' position servos lag by ~0.2 s (``actuator_lags``), so a forearm path
    with a jump (a left hand leaping an octave between a bass note and a chord) is not followed
    however the command leads it. Per forearm slide this solves the banded least squares

        min sum_t w_t (x_t - x_ik_t)^2 + effort * sum_t (tau1 x'_t + tau2 x''_t)^2,

    the second term being the feed-forward lead (command minus position) the path asks of the
    servo. (Penalising velocity and acceleration separately, i.e. plain smoothing, measured
    worse on nocturne: it rounds off the arrival at the onset.) Weights: 1 in the steps around
    each press onset of the hand, ``_HOLD_W`` while it holds keys, ``_FREE_W`` while it only
    hovers, so the hand moves during its free time and arrives early. Optional (see
    ``retarget.forearm_effort``).

    Args:
        q_ik: (T, nq) IK solution.
        led: (T, 10) key each finger is commanded to press (-1 none).
        tx_ty_qpos: per hand, the qpos addresses of forearm_tx and forearm_ty.
        lags: (tau1, tau2) of those slides, same layout as ``tx_ty_qpos`` (s, s^2).
        dt: control timestep (s).

    Returns:
        (T, nq) array, NaN except the planned forearm coordinates.
    """
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    t = len(q_ik)
    out = np.full(q_ik.shape, np.nan)
    if t < 3:
        return out
    d1 = sparse.diags([-0.5, 0.5], [-1, 1], shape=(t, t)).tolil()
    d1[0, :2] = [-1.0, 1.0]
    d1[t - 1, t - 2:] = [-1.0, 1.0]
    d2 = sparse.diags([1.0, -2.0, 1.0], [-1, 0, 1], shape=(t, t)).tolil()
    d2[0, :3] = [0.0, 0.0, 0.0]
    d2[t - 1, t - 3:] = [0.0, 0.0, 0.0]
    d1, d2 = d1.tocsr() / dt, d2.tocsr() / dt ** 2
    prev = np.full_like(led, -1)
    prev[1:] = led[:-1]
    onset = (led >= 0) & (led != prev)
    for h, adr in enumerate(tx_ty_qpos):
        fingers = slice(5 * h, 5 * h + 5)
        w = np.where((led[:, fingers] >= 0).any(axis=1), _HOLD_W, _FREE_W)
        on = onset[:, fingers].any(axis=1)
        near = on.copy()
        near[1:] |= on[:-1]
        near[:-1] |= on[1:]
        w[near] = 1.0
        for j, a in enumerate(adr):
            lead = lags[0][h][j] * d1 + lags[1][h][j] * d2
            lhs = sparse.diags(w) + effort * (lead.T @ lead)
            out[:, a] = spsolve(lhs.tocsc(), w * q_ik[:, a])
    return out


def preposition_forearm(q_ik: np.ndarray, led: np.ndarray, tx_ty_qpos: list[np.ndarray],
                        lead: int) -> np.ndarray:
    """Forearm path that heads for a hand's next press as soon as the hand is free.

    While a hand presses nothing, its forearm is held where the IK put it ``lead`` steps later
    (never past the hand's next press), so its lagging servos start the move as soon as the
    previous note is released instead of when the hovering fingers' targets move.

    Args:
        q_ik: (T, nq) IK solution.
        led: (T, 10) key each finger is commanded to press (-1 none).
        tx_ty_qpos: per hand, the qpos addresses of forearm_tx and forearm_ty.
        lead: steps of look-ahead.

    Returns:
        (T, nq) array, NaN except the forearm coordinates of the free steps.
    """
    t_len = len(q_ik)
    out = np.full(q_ik.shape, np.nan)
    for h, adr in enumerate(tx_ty_qpos):
        free = (led[:, 5 * h:5 * h + 5] < 0).all(axis=1)
        nxt = t_len - 1
        for t in range(t_len - 1, -1, -1):
            if not free[t]:
                nxt = t
                continue
            out[t, adr] = q_ik[min(t + lead, nxt), adr]
    return out


def release_for_jumps(led: np.ndarray, speed_m_s: float, dt: float = schema.CONTROL_TIMESTEP_S
                      ) -> np.ndarray:
    """Ends held keys early where the same hand must leap to its next onset.

    A hand holding keys (a bass note) while its next onset lies far from them (centroids ``_JUMP_M``
    apart, e.g. the chord an octave up) can only make the onset if it lets go first: its forearm servos need
    about ``distance / speed_m_s`` to get there. Presses are cut at that time before the onset,
    never shorter than ``_MIN_HOLD_STEPS`` (the onset itself is what is scored; a note that
    cannot be held is better released than dragging the hand away from the next one).

    Args:
        led: (T, 10) key each finger presses per step (-1 none).
        speed_m_s: forearm transport speed the schedule allows for (m/s); <= 0 disables.

    Returns:
        a new (T, 10) schedule.
    """
    from pandora_data.piano import geometry

    out = led.copy()
    if speed_m_s <= 0:
        return out
    y = geometry().center[:, 1]
    prev = np.full_like(led, -1)
    prev[1:] = led[:-1]
    onset = (led >= 0) & (led != prev)
    for h in range(2):
        fingers = np.arange(5 * h, 5 * h + 5)
        for t0 in np.nonzero(onset[1:, fingers].any(axis=1))[0] + 1:
            new = [f for f in fingers if onset[t0, f]]
            held = [f for f in fingers if out[t0 - 1, f] >= 0 and f not in new]
            if not held:
                continue
            dist = abs(np.mean(y[led[t0, new]]) - np.mean(y[out[t0 - 1, held]]))
            if dist < _JUMP_M:  # the hand plays both from about one position: keep holding
                continue
            need = int(np.ceil(dist / speed_m_s / dt))
            for f in held:
                key = out[t0 - 1, f]
                start = t0 - 1
                while start > 0 and out[start - 1, f] == key:
                    start -= 1
                end = t0
                while end < len(out) and out[end, f] == key:
                    end += 1
                cut = max(t0 - need, start + _MIN_HOLD_STEPS)
                out[cut:end, f] = -1
    return out


def _drop_unreachable(rt, ik_mod, fingertips, kof, depth, params) -> tuple[np.ndarray, int]:
    """Removes presses the IK cannot reach (beyond the hand's span, across the other hand).

    An unreachable press target is not merely missed: the IK spreads its error over the hand,
    so its finger and neighbours land between keys and strike wrong ones. One IK pass over the
    expert targets finds presses whose finger stays more than ``retarget.drop_mm`` from its key
    over the press's first steps; those presses become hovering (the other fingers are then
    met exactly). (Also cutting holds whose error grows later measured worse on nocturne.)

    Returns:
        (key_of_finger without those presses, number of presses dropped).
    """
    limit = params["drop_mm"] * 1e-3
    if limit <= 0:
        return kof, 0
    targets, led, guided = _expert_targets(ik_mod, fingertips, kof, depth.copy(),
                                           np.zeros(kof.shape), np.zeros(kof.shape, np.int64),
                                           np.zeros(kof.shape), params)
    clear = led < 0
    t0 = time.perf_counter()
    res = rt.ik.solve_trajectory(targets, clear=clear,
                                 weights=np.where(clear & ~guided, params["hover_weight"], 1.0))
    rt.ik_s += time.perf_counter() - t0
    rt.ik_frames += len(targets)
    rt.ik_iters += int(res.iterations.sum())
    base = params["lead_steps"]
    out = kof.copy()
    dropped = 0
    prev = np.full_like(kof, -1)
    prev[1:] = kof[:-1]
    for t, f in np.argwhere((kof >= 0) & (kof != prev)):
        k = kof[t, f]
        end = t
        while end < len(kof) and kof[end, f] == k:
            end += 1
        s0 = max(t - base, 0)  # the led press starts ``base`` steps before the onset
        err = res.error[s0:min(s0 + _DROP_CHECK_STEPS, len(kof)), f]
        if np.nanmin(err) > limit:
            out[t:end, f] = -1
            dropped += 1
    return out, dropped


def _led_values(values: np.ndarray, lead: int) -> np.ndarray:
    if lead <= 0:
        return values.copy()
    out = np.repeat(values[-1:], len(values), axis=0)
    out[:-lead] = values[lead:]
    return out


class _ContactMap:
    """Which finger (0-9) and which key (0-87) each geom of the env belongs to (-1 if none)."""

    def __init__(self, env):
        model = env.physics.model
        self.finger = np.full(model.ngeom, -1, dtype=np.int64)
        self.key = np.full(model.ngeom, -1, dtype=np.int64)
        for g in range(model.ngeom):
            body = model.body(model.geom_bodyid[g]).name
            name = model.id2name(g, "geom") or ""
            if "key_geom_" in name:
                self.key[g] = int(name.rsplit("_", 1)[1])
                continue
            leaf = body.rsplit("/", 1)[-1]
            for h, prefix in enumerate(("rh_", "lh_")):
                if leaf.startswith(prefix):
                    digit = _FINGER_OF_LINK.get(leaf[len(prefix):len(prefix) + 2])
                    if digit is not None:
                        self.finger[g] = 5 * h + digit

    def touches(self, physics) -> list[tuple[int, int]]:
        """(key, finger) pairs in contact now."""
        out = []
        con = physics.data.contact
        for i in range(physics.data.ncon):
            g1, g2 = con.geom1[i], con.geom2[i]
            if self.key[g1] >= 0 and self.finger[g2] >= 0:
                out.append((int(self.key[g1]), int(self.finger[g2])))
            elif self.key[g2] >= 0 and self.finger[g1] >= 0:
                out.append((int(self.key[g2]), int(self.finger[g1])))
        return out


_FINGER_OF_LINK = {"th": 0, "ff": 1, "mf": 2, "rf": 3, "lf": 4}


class _Expert:
    """Closed-loop corrector around the planned expert action (RoboPianist ``replay`` hook).

    Before step k it adds (a) an integral term on the forearm slides, whose position servos
    (kp 300 N/m, critically damped) settle short of their target under the drag of fingers on
    keys, and (b) an IK re-solve of step k's targets when the last step showed trouble: a finger
    touching a key it must not play is lifted (or, when it presses a neighbour, pushed toward its
    own key), a finger whose key is late going down is pressed deeper. After each step it records
    those events so the next pass can act on them earlier.
    """

    def __init__(self, ik, targets, led, goal, q_plan, cmap, params, clear=None):
        from pandora_data.robot.action import _action_map

        self.ik, self.targets, self.led, self.clear = ik, targets, led, clear
        self.goal = goal[:, :schema.NUM_KEYS] > 0.5
        self.q_plan = q_plan
        self.mat, self.lo, self.hi = _action_map(ik.scene)
        self.cmap = cmap
        self.ki = params["forearm_ki"]
        n = len(targets)
        self.integral = np.zeros(len(_FOREARM_ACTIONS))
        self.want_arm = (q_plan @ self.mat.T)[:, _FOREARM_ACTIONS]
        self.lift_next = np.zeros(schema.NUM_FINGERS)
        self.deep_next = np.zeros(schema.NUM_FINGERS)
        self.shift_next = np.zeros(schema.NUM_FINGERS)
        self.touch_log: list[list[tuple[int, int]]] = [[] for _ in range(n)]
        self.resolves = 0

    def act(self, k: int, a: np.ndarray, env) -> np.ndarray:
        del env  # everything needed was observed after the previous step
        a = np.array(a, dtype=np.float64)
        a[_FOREARM_ACTIONS] += self.integral
        if self.lift_next.any() or self.deep_next.any() or self.shift_next.any():
            tg = self.targets[k].copy()
            tg[:, 2] += self.lift_next - self.deep_next
            tg[:, 1] += self.shift_next
            self.ik.reset(self.q_plan[k])
            q, _ = self.ik.solve(tg, clear=None if self.clear is None else self.clear[k])
            a[:schema.ACTION_DIM - 1] += self.mat @ (q - self.q_plan[k])
            self.resolves += 1
        a[:schema.ACTION_DIM - 1] = np.clip(a[:schema.ACTION_DIM - 1], self.lo, self.hi)
        return a

    def observe(self, k: int, env) -> None:
        from pandora_data.piano import geometry

        task, physics = env.task, env.physics
        lengths = np.concatenate([physics.bind(task.right_hand.actuators).length,
                                  physics.bind(task.left_hand.actuators).length])
        err = self.want_arm[k] - lengths[_FOREARM_ACTIONS]
        self.integral = np.clip(self.integral + self.ki * err, -_MAX_INTEGRAL_M, _MAX_INTEGRAL_M)
        n = len(self.goal)
        nxt = min(k + 1, n - 1)
        allowed = self.goal[k] | self.goal[nxt]
        touches = self.cmap.touches(physics)
        self.touch_log[k] = touches
        lift = np.zeros(schema.NUM_FINGERS)
        shift = np.zeros(schema.NUM_FINGERS)
        g = geometry()
        for key, f in touches:
            mine = self.led[nxt, f]
            if allowed[key] and mine in (key, -1):
                continue
            if key == mine:
                continue
            if mine >= 0:  # pressing its own key and brushing a neighbour: move off it
                shift[f] = _ONLINE_SHIFT_M * np.sign(g.center[mine, 1] - g.center[key, 1])
            else:
                lift[f] = _ONLINE_LIFT_M
        deep = np.zeros(schema.NUM_FINGERS)
        active = task.piano.activation
        for f in range(schema.NUM_FINGERS):
            key = self.led[nxt, f]
            if key >= 0 and self.goal[min(k, n - 1), key] and not active[key]:
                deep[f] = _ONLINE_DEEPER_M
        self.lift_next, self.shift_next, self.deep_next = lift, shift, deep


def _learn(depth, lift, lead, shift, kof, rep, goal, touch_log) -> tuple[int, int]:
    """Pass-to-pass corrections from one closed-loop replay; returns (missed, wrong) onsets."""
    from pandora_data.metrics import _onsets
    from pandora_data.piano import geometry

    g = geometry()
    true = goal[:, :schema.NUM_KEYS] > 0.5
    pred = rep.key_states
    n = len(pred)
    ons = _onsets(pred)
    key_down = np.zeros_like(pred)
    key_down[ons[:, 0], ons[:, 1]] = True
    missed = 0
    for t, k in _onsets(true):
        lo, hi = max(t - _ONSET_TOLERANCE_STEPS, 0), min(t + _ONSET_TOLERANCE_STEPS + 1, n)
        if key_down[lo:hi, k].any():
            continue
        missed += 1
        end = t
        while end < n and true[end, k]:
            end += 1
        for f in np.nonzero(kof[t] == k)[0]:
            depth[t:end, f] = np.minimum(depth[t:end, f] + _DEEPER_M,
                                         depth[t:end, f].min() + _MAX_EXTRA_DEPTH_M)
            lead[t, f] = min(lead[t, f] + 1, _MAX_LEAD)
    wrong = 0
    for t, k in ons:
        if true[max(t - 1, 0):t + 2, k].any():
            continue
        wrong += 1
        fingers = {f for s in range(max(t - 1, 0), t + 1) for kk, f in touch_log[s] if kk == k}
        if not fingers:  # no recorded touch (pressed through another key): nearest fingertip
            d = np.linalg.norm(rep.fingertips[t, :, :2] - g.center[k, :2], axis=1)
            fingers = {int(np.argmin(d))}
        for f in fingers:
            lo = max(t - _LIFT_BEFORE_STEPS, 0)
            mine = kof[t, f]
            if mine >= 0 and mine != k:
                shift[lo:t + 1, f] += _SHIFT_M * np.sign(g.center[mine, 1] - g.center[k, 1])
            elif mine < 0:
                lift[lo:t + 1, f] += _LIFT_M
    return missed, wrong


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
    kof, dropped = _drop_unreachable(rt, ik_mod, fingertips, kof, depth, params)
    lift = np.zeros(kof.shape)
    shift = np.zeros(kof.shape)
    lead = np.zeros(kof.shape, dtype=np.int64)
    cmap = _ContactMap(rt.env)
    best = None
    history = []
    for p in range(params["correction_passes"] + 1):
        targets, led, guided = _expert_targets(ik_mod, fingertips, kof, depth.copy(), lift, lead,
                                               shift,
                                       params)
        # Equal fingertip weights: favouring onsets over hovering fingers measured worse (the
        # neglected fingers then hit neighbouring keys).
        clear = led < 0
        # Presses first: hovering fingers only need to stay clear of the keys (a hard IK
        # constraint), so their human positions are a weak preference.
        weights = np.where(clear & ~guided, params["hover_weight"], 1.0)
        act, res = rt.actions(targets, sustain, f"retarget expert pass {p}", clear=clear,
                              weights=weights, plan_forearm_for=led,
                              forearm_lead=params["forearm_lead_steps"])
        expert = _Expert(rt.ik, targets, led, goal, res.qpos, cmap, params, clear)
        t0 = time.perf_counter()
        rep = rt.replay(act, controller=expert)
        rt.online_s += time.perf_counter() - t0
        missed, wrong = _learn(depth, lift, lead, shift, kof, rep, goal, expert.touch_log)
        history.append({**_prf4(rep.metrics), "missed": missed, "wrong": wrong,
                        "online_resolves": expert.resolves})
        ctx.log(f"retarget pass {p}: onset F1 {rep.metrics['onset_f1']:.3f}, "
                f"F1 {rep.metrics['f1']:.3f}, missed {missed}, wrong {wrong}")
        if best is None or rep.metrics["onset_f1"] > best[2].metrics["onset_f1"]:
            best = (rep.actions, res, rep, targets, p)
        if rep.metrics["onset_f1"] >= 1.0:
            break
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
    press_err = res.error[(kof >= 0) & ~np.isnan(res.error)] * 1e3
    frames = rt.ik_frames
    return {
        "frames": n,
        "replay": _prf4(rep.metrics),
        "nominal_replay": _prf4(nominal_rep.metrics),
        "ik_error_mm": {"median": round(float(np.median(err)), 3) if err.size else None,
                        "p95": round(float(np.percentile(err, 95)), 3) if err.size else None},
        "ik_error_press_mm": _stats(press_err),
        "ik_press_over_5mm": round(float((press_err > _FAR_MM).mean()), 4) if press_err.size
        else None,
        "max_hand_span_m": _max_spans(kof),
        "ik_iterations_per_frame": round(rt.ik_iters / max(frames, 1), 3),
        "presses_dropped": dropped,
        "correction_passes": len(history) - 1,
        "best_pass": best_pass,
        "passes": history,
        "onsets": int(rep.metrics["onsets"]),
        "onsets_hit": int(rep.metrics["onsets_hit"]),
        "timings": {"ik_s": round(rt.ik_s, 3), "replay_s": round(rt.replay_s, 3),
                    "ik_frames_per_s": round(frames / rt.ik_s, 1) if rt.ik_s else None,
                    "replay_steps_per_s": round(rep.steps_per_s, 1)},
    }


def _stats(err_mm: np.ndarray) -> dict[str, float | None]:
    if not err_mm.size:
        return {"median": None, "p95": None}
    return {"median": round(float(np.median(err_mm)), 3),
            "p95": round(float(np.percentile(err_mm, 95)), 3)}


def _max_spans(kof: np.ndarray) -> list[float]:
    """Per hand, the widest y distance between keys its fingers hold at once (m)."""
    from pandora_data.piano import geometry

    y = geometry().center[:, 1]
    out = []
    for h in range(2):
        keys = kof[:, 5 * h:5 * h + 5]
        ys = np.where(keys >= 0, y[np.clip(keys, 0, None)], np.nan)
        held = (keys >= 0).sum(axis=1) >= 2
        span = np.nanmax(ys[held], axis=1) - np.nanmin(ys[held], axis=1) if held.any() else [0.0]
        out.append(round(float(np.max(span)), 4))
    return out


STAGE = StageSpec(name="retarget", run=run, inputs=_inputs, outputs=_outputs, params=_params)
