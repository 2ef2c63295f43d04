"""Retargeting one song: the expert plan's IK and actions, and the closed-loop passes.

The retarget stage (:mod:`pandora_data.stages.retarget`) runs these in order:

1. :func:`schedule_presses`: presses the IK cannot reach are handed to the other hand's thumb,
   rolled, or dropped (:mod:`pandora_data.robot.plan`).
2. :func:`plan_expert`: the plan's targets, their IK with the forearms planned against their
   servos (:func:`pandora_data.robot.servo.servo_forearm`), and its open-loop action (the
   episode's ``action.nominal``).
3. :func:`correct`: closed-loop passes of :class:`~pandora_data.robot.expert.ClosedLoopExpert`
   in RoboPianist's physics with learnt feed-forward between them
   (:func:`pandora_data.robot.ilc.learn_feedforward`); the best pass is kept.
4. :func:`learn_nominal`: open-loop replays of the kept plan with a feed-forward learnt the same
   way (no feedback within a replay); the best is the episode's ``action.nominal``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import schema
from pandora_data.robot.action import FOREARM_ACTIONS
from pandora_data.robot.config import RetargetConfig
from pandora_data.robot.plan import (
    APPROACH_STEPS,
    expert_targets,
    hand_over,
    ik_masks,
    infeasible_holds,
    press_end,
)
from pandora_data.robot.schedule import press_starts

_DROP_CHECK_STEPS = 3  # nocturne: 16 presses dropped with 2 (onset F1 0.724), 10 with 3 (0.731)
_ONSET_TIE = 0.01  # passes this close in note-onset F1 are ranked by per-step F1


@dataclass
class Timings:
    """Where the stage's time went (s), and the IK's work (``nominal_s``: :func:`learn_nominal`,
    its first replay included)."""

    ik_s: float = 0.0
    replay_s: float = 0.0
    online_s: float = 0.0
    ik_frames: int = 0
    ik_iters: int = 0
    nominal_s: float = 0.0


class Retargeter:
    """IK, action mapping and physics replay for one song.

    Args:
        cfg: the retarget options.
        midi: the episode's MIDI (``aligned.mid``), which RoboPianist plays.
        progress: optional ``progress(desc, total, done)``.
    """

    def __init__(self, cfg: RetargetConfig, midi: Path,
                 progress: Callable[[str, int, int], None] | None = None):
        from pandora_data.robot.action import _action_map
        from pandora_data.robot.env import make_env
        from pandora_data.robot.ik import HandsIK, IKOptions
        from pandora_data.robot.servo import forearm_servos

        self.cfg = cfg
        self.midi = midi
        self.progress = progress or (lambda desc, total, done: None)
        self.ik = HandsIK(IKOptions(press_depth_m=cfg.press_depth_m, clearance_m=cfg.clearance_m,
                                    hand_scale=cfg.hand_scale, min_hand_gap_m=cfg.min_hand_gap_m))
        self.env = make_env(midi)
        s = self.ik.scene
        self.forearm_qpos = [np.array([s.tx_qpos[h], s.joint_qpos(s.joint_names[h][-1])])
                             for h in range(2)]
        self.servos = forearm_servos(s, schema.CONTROL_TIMESTEP_S)
        _, lo, hi = _action_map(s)
        self.arm_lo = lo[FOREARM_ACTIONS].reshape(2, 2)
        self.arm_hi = hi[FOREARM_ACTIONS].reshape(2, 2)
        self.timings = Timings()

    @property
    def steps(self) -> int:
        """RoboPianist's episode length for the MIDI (control steps)."""
        return len(self.env.task._notes)

    def solve(self, targets: np.ndarray, clear: np.ndarray | None = None,
              weights: np.ndarray | None = None, fixed: np.ndarray | None = None):
        """:meth:`HandsIK.solve_trajectory`, timed."""
        t0 = time.perf_counter()
        res = self.ik.solve_trajectory(targets, clear=clear, weights=weights, fixed=fixed)
        self.timings.ik_s += time.perf_counter() - t0
        self.timings.ik_frames += len(targets)
        self.timings.ik_iters += int(res.iterations.sum())
        return res

    def to_actions(self, qpos: np.ndarray, sustain: np.ndarray) -> np.ndarray:
        """(T, 45) RoboPianist actions of an IK trajectory, with the servo-lag feed-forward.

        The episode starts from RoboPianist's zero pose: the feed-forward sees that first sample,
        so the first steps are commanded hard enough to get there in time.
        """
        from pandora_data.robot.action import lead_compensate, qpos_to_action

        start = qpos_to_action(np.zeros(self.ik.scene.model.nq), sustain[:1])[None]
        act = np.concatenate([start, qpos_to_action(qpos, sustain)])
        return lead_compensate(act, schema.CONTROL_TIMESTEP_S)[1:]

    def replay(self, actions: np.ndarray, controller=None, stop_below: float | None = None):
        """:func:`pandora_data.robot.env.replay` on this song's env, timed."""
        from pandora_data.robot.env import replay

        t0 = time.perf_counter()
        rep = replay(actions, self.midi, env=self.env, controller=controller,
                     stop_below=stop_below)
        self.timings.replay_s += time.perf_counter() - t0
        return rep


@dataclass
class Schedule:
    """The press schedule after the reachability checks.

    Attributes:
        kof: (T, 10) key per finger and step, goal timing (-1 none).
        dropped, handed_over, rolled: presses dropped, given to the other thumb, chords rolled.
        checked: the last check's IK, where it kept every press (the expert's free IK), or None.
    """

    kof: np.ndarray
    dropped: int = 0
    handed_over: int = 0
    rolled: int = 0
    checked: Any = None


def _drop_unreachable(rt: Retargeter, fingertips: np.ndarray, kof: np.ndarray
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
    cfg = rt.cfg
    limit = cfg.drop_mm * 1e-3
    if limit <= 0:
        return kof, [], None
    targets, led, guided = expert_targets(fingertips, kof, cfg)
    clear, weights = ik_masks(led, guided, cfg)
    res = rt.solve(targets, clear=clear, weights=weights)
    out = kof.copy()
    dropped = []
    for t, f in np.argwhere(press_starts(kof)):
        k = kof[t, f]
        end = press_end(kof, t, f)
        s0 = max(t - cfg.lead_steps, 0)  # the led press starts this many steps before the onset
        err = res.error[s0:min(s0 + _DROP_CHECK_STEPS, len(kof)), f]
        if np.nanmin(err) > limit:
            out[t:end, f] = -1
            dropped.append((int(t), int(end), int(f), int(k)))
    return out, dropped, res


def held_config(cfg: RetargetConfig) -> RetargetConfig:
    """The schedule options of the held plan (``retarget.held_*`` in place of the configured)."""
    return dataclasses.replace(cfg, hold_steps=cfg.held_hold_steps,
                               lead_depth_m=cfg.held_lead_depth_m, jump_m=cfg.held_jump_m)


def plans(rt: Retargeter, fingertips: np.ndarray, sched: Schedule, sustain: np.ndarray
          ) -> list[ExpertPlan]:
    """The expert plans :func:`correct` chooses between: the configured schedule and, with
    ``retarget.held_plan``, one that holds every note to its goal release
    (``held_hold_steps``, ``held_lead_depth_m``, ``held_jump_m``)."""
    out = [plan_expert(rt, fingertips, sched, sustain)]
    cfg = rt.cfg
    if cfg.held_plan:
        held = held_config(cfg)
        if held != cfg:
            out.append(dataclasses.replace(plan_expert(rt, fingertips, sched, sustain, held),
                                           name="held"))
    return out


def spliced_plan(rt: Retargeter, fingertips: np.ndarray, sched: Schedule, sustain: np.ndarray,
                 cut: np.ndarray) -> ExpertPlan:
    """The held plan with the holds ``cut`` let go of (:func:`~pandora_data.robot.plan.holds_to_cut`:
    where the configured plan's earlier release played better)."""
    plan = plan_expert(rt, fingertips, sched, sustain, held_config(rt.cfg), cut=cut)
    return dataclasses.replace(plan, name="spliced")


def schedule_presses(rt: Retargeter, fingertips: np.ndarray, kof: np.ndarray) -> Schedule:
    """Drops, hands over or rolls the presses the IK cannot reach, and checks the result again."""
    kof, unreachable, checked = _drop_unreachable(rt, fingertips, kof)
    out = Schedule(kof=kof, dropped=len(unreachable), checked=checked)
    if not unreachable:
        return out
    out.checked = None  # the check's IK was of a schedule with those presses
    out.kof, out.handed_over, out.rolled = hand_over(kof, unreachable,
                                                     rt.cfg.lead_steps + APPROACH_STEPS)
    out.dropped -= out.handed_over + out.rolled
    if out.handed_over or out.rolled:  # check the new presses (and the rest) once more
        out.kof, again, checked = _drop_unreachable(rt, fingertips, out.kof)
        out.dropped += len(again)
        out.checked = None if again else checked
    return out


@dataclass
class ExpertPlan:
    """The corrected expert's open-loop plan.

    Attributes:
        targets: (T, 10, 3) fingertip targets (m).
        led: (T, 10) the commanded press schedule (-1 none).
        guided: (T, 10) bool, approach and lift steps.
        clear: (T, 10) bool, fingers held above the keys.
        ik: the IK result with the forearms where their planned commands take them.
        actions: (T, 45) its open-loop RoboPianist action (``action.nominal``).
        arm: the forearm MPC's ``(terms, servos, lo, hi)``, or None (open-loop forearms).
        name: which schedule variant it is, for reports (``configured``, ``held`` or
            ``spliced``).
        holds_cut: held steps let go because the IK could not keep them on their keys
            (``retarget.hold_tol_mm``; count of finger-steps).
        splice: for the spliced plan, the held plan's extra hold steps (finger-steps) it let go
            of and those it kept, for its pass's report.
        nominal: its learnt open-loop nominal (:func:`learn_nominal`), where its first pass
            started from that feed-forward (``retarget.start_from_nominal``), else None.
    """

    targets: np.ndarray
    led: np.ndarray
    guided: np.ndarray
    clear: np.ndarray
    ik: Any
    actions: np.ndarray
    arm: tuple | None
    name: str = "configured"
    holds_cut: int = 0
    splice: dict | None = None
    nominal: Any = None


def plan_expert(rt: Retargeter, fingertips: np.ndarray, sched: Schedule,
                sustain: np.ndarray, cfg: RetargetConfig | None = None,
                cut: np.ndarray | None = None) -> ExpertPlan:
    """Targets, IK and open-loop action of the expert (schedule options of ``cfg``, default the
    retargeter's; ``cut``: (T, 10) bool, steps of its holds to let go of).

    The forearm commands are planned against the servos (:func:`servo_forearm`) from a first IK
    with the forearms free (the last reachability check's, where it kept every press), and the IK
    is solved again with the forearms held where those commands will take them, the fingers and
    wrist making up the difference.
    """
    from pandora_data.robot.servo import servo_forearm

    own = cfg is None or cfg == rt.cfg
    cfg = rt.cfg if cfg is None else cfg
    targets, led, guided = expert_targets(fingertips, sched.kof, cfg, cut)
    clear, weights = ik_masks(led, guided, cfg)
    n = len(targets)
    rt.progress("retarget expert IK", n, 0)
    # The check solved the retargeter's own plan.
    checked = sched.checked if own and cut is None else None
    free = checked if checked is not None else rt.solve(targets, clear, weights)
    holds_cut = 0
    if cfg.hold_tol_mm is not None:
        infeasible = infeasible_holds(led, free.error, cfg.hold_tol_mm * 1e-3)
        holds_cut = int(infeasible.sum())
        if holds_cut:
            cut = infeasible if cut is None else cut | infeasible
            targets, led, guided = expert_targets(fingertips, sched.kof, cfg, cut)
            clear, weights = ik_masks(led, guided, cfg)
            free = rt.solve(targets, clear, weights)
    fixed, arm_u, terms = servo_forearm(free.qpos, led, guided, rt.forearm_qpos, rt.servos,
                                        rt.arm_lo, rt.arm_hi)
    res = rt.solve(targets, clear, weights, fixed=fixed)
    rt.progress("retarget expert IK", n, n)
    act = rt.to_actions(res.qpos, sustain)
    act[:, FOREARM_ACTIONS] = arm_u
    arm = (terms, rt.servos, rt.arm_lo, rt.arm_hi) if cfg.forearm_mpc else None
    return ExpertPlan(targets, led, guided, clear, res, act, arm, holds_cut=holds_cut)


@dataclass
class Corrected:
    """The kept closed-loop pass.

    Attributes:
        actions: (T, 45) the applied command (replays open loop to the same key states).
        replay: its :class:`~pandora_data.robot.env.ReplayResult`.
        best_pass: which pass it was (0 = the first).
        plan: the plan it played (one of those given to :func:`correct`).
        history: per pass, its figures.
    """

    actions: np.ndarray
    replay: Any
    best_pass: int
    plan: ExpertPlan
    history: list[dict] = field(default_factory=list)


def better_pass(m: dict, best: dict, top_onset_f1: float) -> bool:
    """Whether a pass with replay metrics ``m`` beats the kept one's (``best``).

    Note-onset F1 first, but among passes within ``_ONSET_TIE`` of the best onset F1 of any pass
    so far (``top_onset_f1``) the one that holds its notes better (RoboPianist's per-step F1)
    wins, unless it sounds more wrong onsets: per-step F1 is the published figure, and a pass
    must not buy it with stray notes.
    """
    if m["onset_f1"] < top_onset_f1 - _ONSET_TIE:
        return False
    if best["onset_f1"] < top_onset_f1 - _ONSET_TIE:
        return True
    if m["onsets_wrong"] > best["onsets_wrong"]:
        return m["onset_f1"] > best["onset_f1"]
    return (m["f1"], m["onset_f1"]) > (best["f1"], best["onset_f1"])


def correct(rt: Retargeter, plans: list[ExpertPlan], goal: np.ndarray,
            log: Callable[[str], None] = print,
            splice: Callable[[np.ndarray], ExpertPlan] | None = None) -> Corrected:
    """Closed-loop passes with learnt feed-forward; the best by :func:`better_pass` is kept.

    Each plan (schedule variant, see :func:`plan_expert`) gets a first pass; the learning passes
    continue the plan whose first pass was best. The first pass's lookahead decides at every
    step, and so does every later one (``retarget.relook_all``; off, a later pass keeps the
    corrections of the pass before and decides again only where that pass missed an onset or
    sounded a wrong one). The passes stop early once ``retarget.patience`` passes in a row did
    not beat the best.

    With ``retarget.splice_plans`` (and two plans), a third plan spliced from the two by their
    first passes (:func:`~pandora_data.robot.plan.holds_to_cut`) gets a first pass too, and with
    ``retarget.splice_rounds`` > 1 so does each further splice of the last one.

    With ``retarget.start_from_nominal`` each plan's nominal is learnt (:func:`learn_nominal`)
    before its first pass, which starts from the nominal's feed-forward, as do the learning
    passes; the kept plan carries its nominal (``ExpertPlan.nominal``).

    A pass that no later pass learns from (a later plan's first pass other than the held plan's
    where it is spliced, the last learning pass, the one that will exhaust the patience) stops
    as soon as its onset F1 can no longer come within ``_ONSET_TIE`` of the best so far
    (:func:`~pandora_data.metrics.onset_f1_bound`): it could not be kept, so stopping it
    changes no result.
    """
    from pandora_data.robot.expert import ContactMap
    from pandora_data.robot.ilc import learn_feedforward

    cfg = rt.cfg
    cmap = ContactMap(rt.env)
    history: list[dict] = []
    best: Corrected | None = None
    top = 0.0
    start = None
    splicing = splice is not None and cfg.splice_plans and len(plans) == 2
    firsts = []
    queue = list(plans)
    while queue:
        plan = queue.pop(0)
        # A pass a splice is judged on (the held plan's, a spliced plan's before the last
        # round) is played to its end.
        again = plan.splice is not None and plan.splice["splice_round"] < cfg.splice_rounds
        judged = splicing and (plan.name == "held" or again)
        stop = None if best is None or judged else top - _ONSET_TIE
        if cfg.start_from_nominal:
            plan = dataclasses.replace(plan, nominal=learn_nominal(rt, plan, log))
        rep, expert = _one_pass(rt, plan, goal, cmap, {}, _start(plan), None, None, history, log,
                                stop)
        firsts.append((plan, rep))
        if plan.splice:
            history[-1].update(plan.splice)
        if judged:
            done = plan.splice["splice_round"] if plan.splice else 0
            queue += _spliced(firsts[0], (plan, rep), firsts[1][0], goal, cfg, splice, done)
        if rep.stopped_at is not None:
            continue
        top = max(top, rep.metrics["onset_f1"])
        if best is None or better_pass(rep.metrics, best.replay.metrics, top):
            best = Corrected(rep.actions, rep, len(history) - 1, plan=plan)
            start = (rep, expert)
        if _perfect(rep.metrics):
            break
    plan = best.plan
    rep, expert = start
    memo = expert.memo  # the plan's online IK answers and MPC laws, for every pass
    feedforward = _start(plan)
    if feedforward is None:
        feedforward = np.zeros((len(plan.led), schema.ACTION_DIM - 1))
    stale = 0
    for i in range(cfg.correction_passes):
        if _perfect(rep.metrics) or stale >= cfg.patience:
            break
        last = i == cfg.correction_passes - 1 or stale == cfg.patience - 1
        feedforward = learn_feedforward(feedforward, expert.tracking_error, plan.led, plan.guided,
                                        cfg.ilc_gain)
        decide_at = corrections = None
        if not cfg.relook_all:
            decide_at, keep = _trouble(rep.key_states, goal)
            corrections = tuple(np.where(keep[:, None], c, 0 * c) for c in expert.corrections)
        rep, expert = _one_pass(rt, plan, goal, cmap, memo, feedforward, corrections, decide_at,
                                history, log, top - _ONSET_TIE if last else None)
        if rep.stopped_at is None:
            top = max(top, rep.metrics["onset_f1"])
        if rep.stopped_at is None and better_pass(rep.metrics, best.replay.metrics, top):
            best = Corrected(rep.actions, rep, len(history) - 1, plan=plan)
            stale = 0
        else:
            stale += 1
    best.history = history
    return best


def _start(plan: ExpertPlan) -> np.ndarray | None:
    """The feed-forward a plan's first pass starts from: its learnt nominal's, or None."""
    return None if plan.nominal is None else plan.nominal.feedforward


def _spliced(configured: tuple, last: tuple, held: ExpertPlan, goal: np.ndarray,
             cfg: RetargetConfig, splice: Callable[[np.ndarray], ExpertPlan], done: int = 0
             ) -> list[ExpertPlan]:
    """The next spliced plan (none where it would equal the configured or the last plan).

    ``configured`` and ``last`` are (plan, first pass) pairs: the configured plan's and the
    plan last spliced from (the held plan itself in the first round, ``done`` = 0; in a later
    round of ``retarget.splice_rounds`` the last spliced plan, whose remaining extra holds are
    judged against the configured pass on top of its cuts).
    """
    from pandora_data.metrics import onset_errors
    from pandora_data.robot.plan import holds_to_cut
    from pandora_data.robot.schedule import step_before

    (conf, conf_rep), (base, held_rep) = configured, last
    keys = goal[:, :schema.NUM_KEYS] > 0.5
    goal_on = keys & ~step_before(keys, fill=False)
    hits, wrong = [], []
    for rep in (held_rep, conf_rep):
        missed, bad, _ = onset_errors(rep.key_states, goal)
        hit, sounded = goal_on.copy(), np.zeros_like(goal_on)
        hit[missed[:, 0], missed[:, 1]] = False
        sounded[bad[:, 0], bad[:, 1]] = True
        hits.append(hit)
        wrong.append(sounded)
    cut = holds_to_cut(base.led, conf.led, goal_on, hits, wrong, cfg.lead_steps)
    remaining = (base.led >= 0) & (conf.led < 0)
    if not cut.any() or np.array_equal(cut, remaining):
        return []
    cut |= (held.led >= 0) & (base.led < 0)  # the earlier rounds' cuts
    extra = (held.led >= 0) & (conf.led < 0)
    counts = {"splice_round": done + 1, "splice_let_go": int(cut.sum()),
              "splice_kept": int((extra & ~cut).sum())}
    return [dataclasses.replace(splice(cut), splice=counts)]


def _perfect(m: dict) -> bool:
    return m["onset_f1"] >= 1.0 and m["coverage"] >= 1.0


def _one_pass(rt: Retargeter, plan: ExpertPlan, goal: np.ndarray, cmap, memo: dict,
              feedforward, corrections, decide_at, history: list[dict],
              log: Callable[[str], None], stop_below: float | None = None):
    """One closed-loop replay of ``plan``; appends its figures to ``history``.

    With ``stop_below``, the replay stops once its onset F1 cannot reach that; its figures are
    then those of the steps played, with ``stopped_at``.

    Returns:
        (its :class:`~pandora_data.robot.env.ReplayResult`, its
        :class:`~pandora_data.robot.expert.ClosedLoopExpert`).
    """
    from pandora_data.robot.expert import ClosedLoopExpert

    expert = ClosedLoopExpert(rt.ik, plan.targets, plan.led, goal, plan.ik.qpos, cmap, rt.cfg,
                              plan.actions, plan.clear, plan.arm, feedforward=feedforward,
                              memo=memo, corrections=corrections, decide_at=decide_at)
    t0 = time.perf_counter()
    rep = rt.replay(plan.actions, controller=expert, stop_below=stop_below)
    rt.timings.online_s += time.perf_counter() - t0
    m = rep.metrics
    if rep.stopped_at is not None:
        history.append({"plan": plan.name, "stopped_at": rep.stopped_at,
                        "seconds": round(time.perf_counter() - t0, 2)})
        log(f"retarget pass {len(history) - 1} ({plan.name} plan): stopped at step "
            f"{rep.stopped_at} of {len(plan.led)}, its onset F1 could no longer reach "
            f"{stop_below:.3f}")
        return rep, expert
    history.append({**prf(m), "plan": plan.name, "missed": int(m["onsets_missed"]),
                    "wrong": int(m["onsets_wrong"]), "online_resolves": expert.resolves,
                    "gated": expert.gated, "lookahead_corrections": expert.chosen,
                    "rollouts_reused": expert.reused, "candidate_rollouts": expert.tried,
                    "candidates_carried": expert.carried,
                    "rollout_steps": list(expert.rollout_steps),
                    "rollouts_pruned": expert.pruned, "candidates_unplayed": expert.skipped,
                    "seconds": round(time.perf_counter() - t0, 2)})
    log(f"retarget pass {len(history) - 1} ({plan.name} plan): onset F1 {m['onset_f1']:.3f}, "
        f"F1 {m['f1']:.3f}, coverage {m['coverage']:.3f}, missed {m['onsets_missed']}, "
        f"wrong {m['onsets_wrong']}")
    return rep, expert


def _trouble(key_states: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the next pass's lookahead decides, and where it keeps this pass's corrections.

    Returns:
        ((T,) bool: steps whose rollout window holds a missed or wrong onset of this pass,
        (T,) bool: the steps outside every such window).
    """
    from pandora_data.metrics import onset_errors
    from pandora_data.robot.expert import LOOKAHEAD_STEPS

    missed, wrong, _ = onset_errors(key_states, goal)
    n = len(key_states)
    bad = np.zeros(n, dtype=bool)
    bad[np.concatenate([missed[:, 0], wrong[:, 0]]).astype(np.int64)] = True
    decide = np.zeros(n, dtype=bool)
    for t in np.nonzero(bad)[0]:
        decide[max(t - LOOKAHEAD_STEPS, 0):t] = True  # rollouts from these steps reach t
    window = decide.copy()
    window[1:] |= decide[:-1]
    for d in range(1, LOOKAHEAD_STEPS):
        window[d:] |= decide[:-d]
    return decide, ~window


@dataclass
class Nominal:
    """The episode's nominal: the kept plan open loop, with a learnt feed-forward.

    Attributes:
        actions: (T, 45) the applied open-loop action (``action.nominal``).
        key_states: (T, 88) its key activations after each step.
        metrics: its replay metrics (:func:`~pandora_data.robot.env.episode_metrics`).
        best_pass: which open-loop replay it is (0: the plan's IK action as it is).
        feedforward: (T, 44) the feed-forward it adds to the plan's hand commands.
        history: per replay, its figures.
    """

    actions: np.ndarray
    key_states: np.ndarray
    metrics: dict
    best_pass: int
    feedforward: np.ndarray
    history: list[dict] = field(default_factory=list)


def better_nominal(m: dict, best: dict, first: dict, slack: float) -> bool:
    """Whether an open-loop replay with metrics ``m`` makes a better nominal than ``best``.

    Per-step F1 decides (the nominal is what the residual policy starts from, and a learnt
    feed-forward mostly holds notes longer), among the replays whose note-onset F1 is no more
    than ``slack`` below the plain plan's (``first``): it must not buy its held notes with the
    onsets.
    """
    if m["onset_f1"] < first["onset_f1"] - slack:
        return False
    return (m["f1"], m["onset_f1"]) > (best["f1"], best["onset_f1"])


def learn_nominal(rt: Retargeter, plan: ExpertPlan, log: Callable[[str], None] = print
                  ) -> Nominal:
    """The kept plan open loop, improved by iterative learning control between replays.

    The plan's open-loop action misses its IK the same way every replay (servos too weak for
    their loads, keys pushing the fingers and the wrist back), so each of
    ``retarget.nominal_passes`` further replays adds ``nominal_gain`` times the last one's
    tracking errors to the hand commands (:func:`~pandora_data.robot.ilc.learn_feedforward`,
    where a hand presses, approaches or leaves a key). Nothing reacts within a replay: the
    nominal stays an open-loop action, what a plan-and-track pipeline would play, and the
    closed-loop expert's ``action`` minus it is still the closed-loop correction. The best
    replay by :func:`better_nominal` is kept.

    The first replay is RoboPianist's (``rt.replay``: its goal scores them all); the learning
    replays play the same physics on a copy of the environment's MuJoCo data
    (:class:`~pandora_data.robot.sim.MjView`, stepped as the environment steps: the stage's
    tests replay the stored nominal in the environment to the same key states), at about half
    the cost of an environment step.
    """
    from pandora_data.robot.action import _action_map
    from pandora_data.robot.env import as_stored, episode_metrics
    from pandora_data.robot.ilc import TrackingRecorder, learn_feedforward
    from pandora_data.robot.sim import MjView

    t0 = time.perf_counter()
    cfg = rt.cfg
    mat, lo, hi = _action_map(rt.ik.scene)
    want = plan.ik.qpos @ mat.T
    hands = slice(0, schema.ACTION_DIM - 1)
    recorder = TrackingRecorder(want)
    rep = rt.replay(plan.actions, controller=recorder)
    goal = rep.goal
    feedforward, error = np.zeros_like(want), recorder.tracking_error
    first = best = Nominal(rep.actions, rep.key_states, rep.metrics, 0, feedforward)
    history = [_nominal_figures(rep.metrics, error)]
    if cfg.nominal_passes:
        rt.env.reset()
        view = MjView(rt.env, copy=True)
    for i in range(1, cfg.nominal_passes + 1):
        feedforward = learn_feedforward(feedforward, error, plan.led, plan.guided,
                                        cfg.nominal_gain)
        actions = np.array(plan.actions[:len(goal)], dtype=np.float64)
        actions[:, hands] = np.clip(actions[:, hands] + feedforward[:len(goal)], lo, hi)
        actions = as_stored(actions)
        error = np.zeros_like(feedforward)
        keys = np.zeros((len(goal), schema.NUM_KEYS), dtype=bool)
        view.load()
        for k, a in enumerate(actions):
            view.step(a)
            error[k] = want[k] - view.lengths()
            keys[k] = view.activation()
        m = episode_metrics(keys, goal)
        history.append(_nominal_figures(m, error))
        if better_nominal(m, best.metrics, first.metrics, cfg.nominal_onset_slack):
            best = Nominal(actions.astype(np.float32), keys, m, i, feedforward)
    best.history = history
    rt.timings.nominal_s += time.perf_counter() - t0
    log(f"retarget nominal: open-loop replay {best.best_pass} of {len(history)} kept, F1 "
        f"{best.metrics['f1']:.3f}, onset F1 {best.metrics['onset_f1']:.3f} (the plan as it "
        f"is: {first.metrics['f1']:.3f}, {first.metrics['onset_f1']:.3f})")
    return best


def _nominal_figures(m: dict, error: np.ndarray) -> dict:
    # Radians and metres together: a figure to compare between replays, not a unit.
    rms = float(np.sqrt(np.mean(error ** 2)))
    return {**prf(m), "wrong": int(m["onsets_wrong"]), "tracking_error_rms": round(rms, 5)}


def prf(m: dict) -> dict[str, float]:
    """The replay figures a report shows, rounded."""
    return {k: round(float(m[k]), 4)
            for k in ("precision", "recall", "f1", "onset_f1", "coverage")}


def max_spans(kof: np.ndarray) -> list[float]:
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
