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
  (``retarget.drop_mm``) are handed to the other hand's thumb or rolled within the onset
  tolerance (:func:`hand_over`), else dropped instead of spreading their error over the hand.
  While a hand approaches a press, its hovering fingers already take the hand shape of that
  onset (:func:`_shape_ahead`). The forearm slides are slow servos (~0.4 s to settle): their
  commands are solved for against a model of the servo (:func:`servo_forearm`,
  :mod:`pandora_data.robot.servo`), so a leap starts as soon as the hand is free, and the IK is
  solved again with the forearms where those commands take them. The finger feed-forward starts
  from RoboPianist's zero pose.
  During the replay (:class:`~pandora_data.robot.expert.ClosedLoopExpert`, RoboPianist ``replay``'s
  controller hook) each step
  re-plans the forearm commands from the measured slide state (receding horizon), adds
  ``retarget.joint_kp`` (the wrist: ``retarget.wrist_kp``) times the last step's tracking error
  to the other actuators' commands,
  holds a finger above the keys while it is not yet over the key it must press
  (``retarget.gate_mm``), and re-solves the IK of the step when the physics showed a finger
  touching a key it must not play (lift it, or nudge a pressing finger off its neighbour) or a
  key late going down (press deeper). Before each press (``retarget.lookahead``) it plays the
  next steps on a copy of the physics with a few corrections and keeps the best one
  (its ``_decide``). The replay is repeated ``retarget.correction_passes`` more times with
  iterative learning control (:func:`learn_feedforward`): each pass adds
  ``retarget.ilc_gain`` times the joint tracking errors of the pass before to the hand
  actuators' commands, where the hand plays, so the weak servos (the thumb base's kp is 0.4, the
  wrist's 8) are led by what they missed last time. The best pass by note-onset F1 is kept;
  replaying its ``action`` open loop reproduces its key states.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import schema, tables
from pandora_data.errors import StageError
from pandora_data.metrics import ONSET_TOLERANCE_STEPS
from pandora_data.robot.action import FOREARM_ACTIONS
from pandora_data.robot.schedule import press_starts, step_after, step_before
from pandora_data.runner import StageContext, StageSpec

_DEFAULT_PRESS_DEPTH_M = 0.01
_DEFAULT_CLEARANCE_M = 0.03  # hovering fingertips this far above the keys under them
# A pass costs a closed-loop replay (~20 s on nocturne, 2-core sandbox). Nocturne, onset F1 of the
# kept pass averaged over press depths 9.7/10/10.3 mm: 0.865 (no pass after the first), 0.904
# (4 more), 0.905 (7 more: the passes after the fourth only add noise).
_DEFAULT_PASSES = 4
# Learning gain on the last pass's tracking errors. Nocturne (as above, 4 passes): 0.888 with the
# errors of every step (not only where the hand plays), 0.896 at 0.8, 0.882 with the errors one
# step ahead (a phase lead: it diverges).
_ILC_GAIN = 0.5
_DEFAULT_MIN_HAND_GAP_M = 0.155  # forearm meshes are ~15 cm wide: closer, they collide
_DEFAULT_HOVER_WEIGHT = 0.2
# A finger this far (y) from its key when it should come down waits above it. Nocturne onset F1:
# 0.482 (8 mm), 0.496 (11), 0.466 (14); white keys are 23.5 mm wide.
_GATE_MM = 11.0  # with the lookahead: 8 and 14 mm scored 0.79-0.81 against 0.838
# Nocturne onset F1 before the lookahead: 0.496 (0), 0.540 (0.3), 0.533 (0.5), 0.472 (1.0); with
# it 0.2 and 0.5 scored 0.79-0.81 against 0.838.
_JOINT_KP = 0.3
# The wrist's gain on its tracking error. Its servo is weak (kp 8 N m/rad): while the thumb presses,
# the keys under the other fingers hold the hand up and the wrist stays ~0.1 rad short of the
# flexion the thumb needs. Nocturne (mean over three press depths): 0.839 at 0.3, 0.865 at 0.8
# (one run at 1.5: 0.830).
_WRIST_KP = 0.8
_SERVO_FREE_W = 0.01  # forearm position weight while the hand is free (1 while it plays)
_SERVO_VEL_W = 1.0  # weight of (dt * forearm velocity)^2 while the hand presses
_TRANSPORT_SPEED = 0.6  # m/s of forearm travel the press schedule leaves time for
_JUMP_M = 0.06  # a hand's onset this far (y, centroids) from the keys it holds is a leap
# A hold cut for a leap keeps its key this long at least. Nocturne, onset F1 averaged over press
# depths 9.7/10/10.3 mm: 0.818 (2 steps), 0.852 (3), 0.865 (4), 0.834 (5). The shortest presses
# were the thumb's: the weak wrist servo had two steps to flex it down onto the key.
_MIN_HOLD_STEPS = 4
_MAX_RELEASE_STEPS = 20  # look this far back for a hold that delays a leap
_APPROACH_STEPS = 3  # a finger hovers over its key this many steps before pressing it
_APPROACH_M = 0.02  # ... this far above the key top
_LIFT_STEPS = 1
_DROP_MM = 8.0  # a press whose IK error stays above this is dropped (see _drop_unreachable)
_DROP_CHECK_STEPS = 3  # nocturne: 16 presses dropped with 2 (onset F1 0.724), 10 with 3 (0.731)
_HAND_OVER_REACH_M = 0.12  # thumb to the hand's furthest key when it takes the other's note
_DEFAULT_LEAD_STEPS = 1
_RELEASE_M = 0.006  # above the key top between two strikes of the same key
_FAR_MM = 5.0  # an IK error above this on a pressing finger: the target is out of reach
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
        "ilc_gain": float(ctx.opt("retarget.ilc_gain", _ILC_GAIN)),
        "hand_scale": float(ctx.opt("retarget.hand_scale", 1.0)),
        "lead_steps": int(ctx.opt("retarget.lead_steps", _DEFAULT_LEAD_STEPS)),
        "min_hand_gap_m": float(ctx.opt("retarget.min_hand_gap_m", _DEFAULT_MIN_HAND_GAP_M)),
        "hover_weight": float(ctx.opt("retarget.hover_weight", _DEFAULT_HOVER_WEIGHT)),
        "transport_speed": float(ctx.opt("retarget.transport_speed", _TRANSPORT_SPEED)),
        "drop_mm": float(ctx.opt("retarget.drop_mm", _DROP_MM)),
        "gate_mm": float(ctx.opt("retarget.gate_mm", _GATE_MM)),
        "forearm_mpc": ctx.flag("retarget.forearm_mpc", True),
        "joint_kp": float(ctx.opt("retarget.joint_kp", _JOINT_KP)),
        "wrist_kp": float(ctx.opt("retarget.wrist_kp", _WRIST_KP)),
        "lookahead": ctx.flag("retarget.lookahead", True),
    }


def _outputs(ctx: StageContext) -> list[Path]:
    return [ctx.wd.episode, extra_path(ctx)]


def _fit_length(a: np.ndarray, n: int) -> np.ndarray:
    """Cuts or pads (repeating the last row) to n rows."""
    if len(a) >= n:
        return a[:n]
    return np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)])


def _press_end(kof: np.ndarray, t: int, f: int) -> int:
    """The step after the run of finger f's key that covers step t (t's key held from t on)."""
    key = kof[t, f]
    end = t + 1
    while end < len(kof) and kof[end, f] == key:
        end += 1
    return end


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
        from pandora_data.robot.action import _action_map
        from pandora_data.robot.servo import forearm_servos

        self._servos = forearm_servos(s, schema.CONTROL_TIMESTEP_S)
        _, lo, hi = _action_map(s)
        self._arm_lo = lo[FOREARM_ACTIONS].reshape(2, 2)
        self._arm_hi = hi[FOREARM_ACTIONS].reshape(2, 2)
        self.ik_s = 0.0
        self.replay_s = 0.0
        self.ik_frames = 0
        self.ik_iters = 0
        self.online_s = 0.0

    def actions(self, targets: np.ndarray, sustain: np.ndarray, desc: str,
                clear: np.ndarray | None = None, weights: np.ndarray | None = None,
                plan_forearm_for: np.ndarray | None = None, guided: np.ndarray | None = None,
                free=None):
        """IK of ``targets`` and its RoboPianist actions.

        With ``plan_forearm_for`` (the led press schedule), the forearm commands are planned
        against the servos (:func:`servo_forearm`) and the IK is solved again with the forearms
        held where those commands will take them, the fingers and wrist making up the difference.
        ``free`` is that first IK (forearms free) where it was solved already, on the same
        targets, clearances and weights (the last drop check's).

        Returns:
            (actions (T, 45), the IK result, and with ``plan_forearm_for`` the forearm MPC's
            ``(terms, servos, lo, hi)`` for :class:`~pandora_data.robot.expert.ClosedLoopExpert`,
            else None).
        """
        from pandora_data.robot.action import lead_compensate, qpos_to_action

        n = len(targets)
        self.ctx.progress(desc, n, 0)
        t0 = time.perf_counter()
        if free is None:
            res = self.ik.solve_trajectory(targets, clear=clear, weights=weights)
        else:
            res = free
        arm_u = arm = None
        if plan_forearm_for is not None:
            if free is None:
                self.ik_frames += n
                self.ik_iters += int(res.iterations.sum())
            fixed, arm_u, terms = servo_forearm(
                res.qpos, plan_forearm_for, guided, self._forearm_qpos, self._servos,
                self._arm_lo, self._arm_hi)
            arm = (terms, self._servos, self._arm_lo, self._arm_hi)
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
        if arm_u is not None:
            act[:, FOREARM_ACTIONS] = arm_u
        return act, res, arm

    def replay(self, actions: np.ndarray, controller=None):
        from pandora_data.robot.env import replay

        t0 = time.perf_counter()
        rep = replay(actions, self.midi, env=self.env, controller=controller)
        self.replay_s += time.perf_counter() - t0
        return rep


def _expert_targets(ik_mod, fingertips, kof, depth, params):
    """Robot targets for the corrected expert: led press schedule, releases, approaches.

    Args:
        depth: (T, 10) press depth below the key top per step and finger (m).

    Returns:
        (targets (T, 10, 3), led key_of_finger (T, 10), guided (T, 10) bool: the approach and
        lift steps of :func:`_approach_and_lift`).
    """
    base = params["lead_steps"]
    led = release_for_jumps(_led(kof, base), params["transport_speed"])
    targets = ik_mod.robot_targets(fingertips, led, press_depth_m=_led_values(depth, base),
                                   clearance_m=params["clearance_m"],
                                   hand_scale=params["hand_scale"])
    hover = led < 0
    # A re-struck key: in the one-step gap lift just off the key instead of flying to hover.
    from pandora_data.piano import geometry

    g = geometry()
    prev, nxt = step_before(led), step_after(led)
    gap = hover & (prev >= 0) & (prev == nxt)
    for t, f in np.argwhere(gap):
        k = prev[t, f]
        targets[t, f] = g.press_point(int(k), thumb=f % schema.FINGERS_PER_HAND == 0)
        targets[t, f, 2] = g.top_z[k] + _RELEASE_M
    _shape_ahead(targets, led, base)
    guided = _approach_and_lift(targets, led, g)
    return targets, led, guided


def _shape_ahead(targets: np.ndarray, led: np.ndarray, base: int) -> None:
    """Hovering fingers take on the hand's shape of the coming onset while it is approached.

    The press schedule is led (``base`` steps) and its key is approached ``_APPROACH_STEPS``
    earlier still, but the human's (or planner's) other fingers only get to the new hand position
    at the onset itself: meanwhile the IK would have to stretch the pressing finger away from
    its fingers' targets and leave the hand between the two positions. From the approach on,
    the hand's hovering fingers aim (in the key plane) where they will be at the onset. Edits
    ``targets`` in place.
    """
    n = len(led)
    src = targets.copy()
    for t, f in np.argwhere(press_starts(led)):
        at = min(t + base, n - 1)
        hand = range(5 * (f // 5), 5 * (f // 5) + 5)
        for s in range(max(t - _APPROACH_STEPS, 0), at):
            for o in hand:
                if o != f and led[s, o] < 0 and led[at, o] < 0 and not np.isnan(src[at, o, 0]):
                    targets[s, o, :2] = src[at, o, :2]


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
    points = g.press_points()
    for t, f in np.argwhere(press_starts(led)):
        k = led[t, f]
        press = points[int(f % schema.FINGERS_PER_HAND == 0)]
        for s in range(t - 1, max(t - 1 - _APPROACH_STEPS, -1), -1):
            if led[s, f] >= 0 or guided[s, f]:
                break
            targets[s, f, :2] = press[k, :2]
            targets[s, f, 2] = max(targets[s, f, 2], g.top_z[k] + _APPROACH_M) \
                if not np.isnan(targets[s, f, 2]) else g.top_z[k] + _APPROACH_M
            guided[s, f] = True
    for t, f in np.argwhere((led >= 0) & (step_after(led) < 0)):
        k = led[t, f]
        press = points[int(f % schema.FINGERS_PER_HAND == 0)]
        for s in range(t + 1, min(t + 1 + _LIFT_STEPS, n)):
            if led[s, f] >= 0 or guided[s, f]:
                break
            targets[s, f, :2] = press[k, :2]
            targets[s, f, 2] = g.top_z[k] + _APPROACH_M
            guided[s, f] = True
    return guided


def servo_forearm(q_ik: np.ndarray, led: np.ndarray, guided: np.ndarray | None,
                  tx_ty_qpos: list[np.ndarray], servos, lo: np.ndarray, hi: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forearm commands planned against the servos' dynamics (:mod:`pandora_data.robot.servo`).

    Where a hand presses, holds or approaches a key (``guided`` steps), its forearm must be where
    the IK put it and at rest; while the hand is free, it should already be heading for its next
    press, weakly. The commands are solved for directly, so a leap starts as soon as the hand is
    free, with whatever overshoot in the command the ctrlrange allows.

    Args:
        q_ik: (T, nq) IK solution.
        led: (T, 10) key each finger is commanded to press (-1 none).
        guided: (T, 10) bool, approach/lift steps of :func:`_approach_and_lift` (or None).
        tx_ty_qpos: per hand, the qpos addresses of forearm_tx and forearm_ty.
        servos: per hand, the (tx, ty) :class:`~pandora_data.robot.servo.ServoModel`.
        lo, hi: (2, 2) ctrlranges of those actuators.

    Returns:
        ((T, nq) NaN except the predicted forearm positions, to hold in the IK;
         (T, 4) commands in RoboPianist's forearm action order (right tx, ty, left tx, ty);
         (3, T, 4) the plan's target, position weight and velocity weight per step and action,
         which the expert's forearm MPC re-solves over its horizon).
    """
    from pandora_data.robot.servo import plan_commands

    t_len = len(q_ik)
    fixed = np.full(q_ik.shape, np.nan)
    cmds = np.zeros((t_len, 4))
    terms = np.zeros((3, t_len, 4))  # target, weight, velocity weight per forearm action
    for h, adr in enumerate(tx_ty_qpos):
        f = slice(5 * h, 5 * h + 5)
        pressing = (led[:, f] >= 0).any(axis=1)
        busy = pressing.copy()
        if guided is not None:
            busy |= guided[:, f].any(axis=1)
        w = np.where(busy, 1.0, _SERVO_FREE_W)
        wv = np.where(pressing, _SERVO_VEL_W, 0.0)
        for j, a in enumerate(adr):
            tgt = q_ik[:, a].copy()
            nxt = tgt[-1]
            # Free and approach steps: where the hand's next press wants it (the IK of a
            # hovering hand compromises between its fingers' targets and stays behind).
            for t in range(t_len - 1, -1, -1):
                if pressing[t]:
                    nxt = tgt[t]
                else:
                    tgt[t] = nxt
            u, x = plan_commands(servos[h][j], tgt, w, wv, float(lo[h, j]), float(hi[h, j]))
            fixed[:, a] = x
            cmds[:, 2 * h + j] = u
            terms[:, :, 2 * h + j] = tgt, w, wv
    return fixed, cmds, terms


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
    onset = press_starts(led)
    for h in range(2):
        fingers = np.arange(5 * h, 5 * h + 5)
        for t0 in np.nonzero(onset[1:, fingers].any(axis=1))[0] + 1:
            new = [f for f in fingers if onset[t0, f]]
            goal_y = float(np.mean(y[led[t0, new]]))
            for f in fingers:
                # The hold of f that is on, or ended most recently, before t0 (a finger that
                # lifts one step before leaping with the hand counts too).
                end = t0
                while end > 0 and out[end - 1, f] < 0 and t0 - end < _MAX_RELEASE_STEPS:
                    end -= 1
                if end == 0 or out[end - 1, f] < 0:
                    continue
                key = out[end - 1, f]
                end = _press_end(out, end - 1, f)  # it may be held on through the onset
                dist = abs(goal_y - y[key])
                if dist < _JUMP_M:  # the hand plays both from about one position: keep holding
                    continue
                need = int(np.ceil(dist / speed_m_s / dt))
                if end <= t0 - need:
                    continue
                start = end - 1
                while start > 0 and out[start - 1, f] == key:
                    start -= 1
                cut = max(t0 - need, start + _MIN_HOLD_STEPS)
                out[cut:end, f] = -1
    return out


def _ik_masks(led: np.ndarray, guided: np.ndarray, params) -> tuple[np.ndarray, np.ndarray]:
    """(clear, weights) of the expert IK: which fingers stay above the keys, and their weights.

    Equal fingertip weights for the presses and the guided approaches: favouring onsets over
    hovering fingers measured worse (the neglected fingers then hit neighbouring keys). The
    other hovering fingers only need to stay clear of the keys (a hard IK constraint), so
    their human positions are a weak preference.
    """
    clear = led < 0
    return clear, np.where(clear & ~guided, params["hover_weight"], 1.0)


def _drop_unreachable(rt, ik_mod, fingertips, kof, depth, params
                      ) -> tuple[np.ndarray, list[tuple[int, int, int, int]], Any]:
    """Removes presses the IK cannot reach (beyond the hand's span, across the other hand).

    An unreachable press target is not merely missed: the IK spreads its error over the hand,
    so its finger and neighbours land between keys and strike wrong ones. One IK pass over the
    expert targets finds presses whose finger stays more than ``retarget.drop_mm`` from its key
    over the press's first steps; those presses become hovering (the other fingers are then
    met exactly). (Also cutting holds whose error grows later measured worse on nocturne.)

    Returns:
        (key_of_finger without those presses, their (start, end, finger, key), the IK of the
        schedule as given, or None when the check is off).
    """
    limit = params["drop_mm"] * 1e-3
    if limit <= 0:
        return kof, [], None
    targets, led, guided = _expert_targets(ik_mod, fingertips, kof, depth, params)
    clear, weights = _ik_masks(led, guided, params)
    t0 = time.perf_counter()
    res = rt.ik.solve_trajectory(targets, clear=clear, weights=weights)
    rt.ik_s += time.perf_counter() - t0
    rt.ik_frames += len(targets)
    rt.ik_iters += int(res.iterations.sum())
    base = params["lead_steps"]
    out = kof.copy()
    dropped = []
    for t, f in np.argwhere(press_starts(kof)):
        k = kof[t, f]
        end = _press_end(kof, t, f)
        s0 = max(t - base, 0)  # the led press starts ``base`` steps before the onset
        err = res.error[s0:min(s0 + _DROP_CHECK_STEPS, len(kof)), f]
        if np.nanmin(err) > limit:
            out[t:end, f] = -1
            dropped.append((int(t), int(end), int(f), int(k)))
    return out, dropped, res


def hand_over(kof: np.ndarray, presses: list[tuple[int, int, int, int]], pad: int
              ) -> tuple[np.ndarray, int, int]:
    """Gives presses one hand cannot reach to the other hand's thumb, where it is free.

    A left hand stretched over a wide chord cannot reach its top note with the thumb (the
    Shadow thumb reaches less far than a pianist's), but the right hand's thumb often can: it is
    free and the right hand plays above that note. The press goes to that thumb when the thumb
    presses nothing from ``pad`` steps before the press to its end and the other hand's keys in
    that time all lie on its own side of the note, within ``_HAND_OVER_REACH_M``.

    Args:
        kof: (T, 10) key per finger and step (-1 none), without the unreachable presses.
        presses: (start, end, finger, key) of the unreachable presses.
        pad: steps before a press the finger must be free (approach and lead).

    Where that thumb is free but its hand plays on the wrong side of the note or too far from
    it, the chord is rolled instead (:func:`_roll`); where the thumb is busy, the press stays
    unreachable.

    Returns:
        (the new schedule, presses handed over, chords rolled).
    """
    from pandora_data.piano import geometry

    y = geometry().center[:, 1]
    out = kof.copy()
    moved = rolled = 0
    for t, end, f, k in presses:
        other = 1 - f // 5
        thumb = 5 * other
        lo, hi = max(t - pad, 0), min(end + 1, len(out))
        if (out[lo:hi, thumb] >= 0).any():
            continue
        keys = out[lo:hi, 5 * other:5 * other + 5]
        ys = y[keys[keys >= 0]]
        # The right hand (other == 0) plays above the note, the left hand below it.
        side = ys - y[k] if other == 0 else y[k] - ys
        if len(ys) and (side.min() <= 0 or side.max() > _HAND_OVER_REACH_M):
            rolled += _roll(out, t, end, f, k)
            continue
        out[t:end, thumb] = k
        moved += 1
    return out, moved, rolled


def _roll(kof: np.ndarray, t: int, end: int, f: int, k: int) -> int:
    """Plays a chord too wide for the hand as a quick arpeggio inside the onset tolerance.

    The hand's other notes of the chord sound one step (``ONSET_TOLERANCE_STEPS``) after
    their press starts and are released right after, and the unreachable note starts one step
    late, once the hand is free to shift toward it: both land within the tolerance of the
    onset. Edits ``kof`` in place; returns 1 if the chord was rolled.
    """
    if end - t < 2:
        return 0
    hand = range(5 * (f // 5), 5 * (f // 5) + 5)
    chord = [o for o in hand if o != f and kof[t, o] >= 0 and (t == 0 or kof[t - 1, o] != kof[t, o])]
    if not chord:
        return 0
    for o in chord:
        kof[t + ONSET_TOLERANCE_STEPS:_press_end(kof, t, o), o] = -1
    kof[t + ONSET_TOLERANCE_STEPS:end, f] = k
    return 1


def _led_values(values: np.ndarray, lead: int) -> np.ndarray:
    if lead <= 0:
        return values.copy()
    out = np.repeat(values[-1:], len(values), axis=0)
    out[:-lead] = values[lead:]
    return out


def learn_feedforward(feedforward: np.ndarray, error: np.ndarray, led: np.ndarray,
                      guided: np.ndarray, gain: float) -> np.ndarray:
    """One iteration of learning control on the hand actuators' commands.

    The next pass commands what this pass's did plus ``gain`` times what the servos then missed
    (planned minus measured actuator length after each step): a servo too weak for its load (a
    thumb base with kp 0.4 held back by a key, a wrist pushed up by the keys under the other
    fingers) is asked for more where it fell short last time. Only the steps where the hand
    presses, approaches or leaves a key learn: elsewhere its tracking does not matter, and
    changing it only perturbs the passes. The forearms are left to their MPC, which re-plans from
    the measured slides anyway.

    Args:
        feedforward: (T, 44) the feed-forward this pass was played with.
        error: (T, 44) its tracking errors (:attr:`ClosedLoopExpert.tracking_error`).
        led: (T, 10) the led press schedule (-1 none).
        guided: (T, 10) bool, approach and lift steps.
        gain: learning gain (0 keeps the feed-forward as it is).

    Returns:
        (T, 44) the next pass's feed-forward.
    """
    step = gain * np.asarray(error, dtype=np.float64)
    step[:, FOREARM_ACTIONS] = 0.0
    busy = (led >= 0) | guided
    hand_actions = schema.HAND_ACTIONS
    for h in range(2):
        fingers = slice(h * schema.FINGERS_PER_HAND, (h + 1) * schema.FINGERS_PER_HAND)
        step[~busy[:, fingers].any(axis=1), h * hand_actions:(h + 1) * hand_actions] = 0.0
    return feedforward + step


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
    nominal, _, _ = rt.actions(nominal_targets, sustain, "retarget nominal IK")
    nominal_rep = rt.replay(nominal)

    depth = np.full(kof.shape, params["press_depth_m"])
    kof, unreachable, checked = _drop_unreachable(rt, ik_mod, fingertips, kof, depth, params)
    handed_over = rolled = 0
    dropped = len(unreachable)
    if unreachable:
        checked = None  # the check's IK was of a schedule with those presses
        kof, handed_over, rolled = hand_over(kof, unreachable,
                                             params["lead_steps"] + _APPROACH_STEPS)
        dropped -= handed_over + rolled
        if handed_over or rolled:  # check the new presses (and the rest) once more
            kof, again, checked = _drop_unreachable(rt, ik_mod, fingertips, kof, depth, params)
            dropped += len(again)
            if again:
                checked = None
    from pandora_data.robot.expert import ClosedLoopExpert, ContactMap

    targets, led, guided = _expert_targets(ik_mod, fingertips, kof, depth, params)
    clear, weights = _ik_masks(led, guided, params)
    # Where the last drop check kept every press, it solved this very IK already.
    act, res, arm = rt.actions(targets, sustain, "retarget expert IK", clear=clear,
                               weights=weights, plan_forearm_for=led, guided=guided,
                               free=checked)
    if not params["forearm_mpc"]:
        arm = None
    cmap = ContactMap(rt.env)
    feedforward = np.zeros((n, schema.ACTION_DIM - 1))
    best = None
    history = []
    for p in range(params["correction_passes"] + 1):
        expert = ClosedLoopExpert(rt.ik, targets, led, goal, res.qpos, cmap, params, act, clear,
                                  arm, feedforward=feedforward)
        t0 = time.perf_counter()
        rep = rt.replay(act, controller=expert)
        rt.online_s += time.perf_counter() - t0
        missed, wrong = int(rep.metrics["onsets_missed"]), int(rep.metrics["onsets_wrong"])
        history.append({**_prf4(rep.metrics), "missed": missed, "wrong": wrong,
                        "online_resolves": expert.resolves, "gated": expert.gated,
                        "lookahead_corrections": expert.chosen})
        ctx.log(f"retarget pass {p}: onset F1 {rep.metrics['onset_f1']:.3f}, "
                f"F1 {rep.metrics['f1']:.3f}, missed {missed}, wrong {wrong}")
        if best is None or rep.metrics["onset_f1"] > best[1].metrics["onset_f1"]:
            best = (rep.actions, rep, p)
        if rep.metrics["onset_f1"] >= 1.0:
            break
        feedforward = learn_feedforward(feedforward, expert.tracking_error, led, guided,
                                        params["ilc_gain"])
    act, rep, best_pass = best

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
        "presses_handed_over": handed_over,
        "chords_rolled": rolled,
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
