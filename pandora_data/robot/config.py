"""The retarget stage's options, one frozen and validated dataclass (:class:`RetargetConfig`).

Every knob of the retargeting (plan, IK, closed-loop expert, learning passes) has its default and
unit here and nowhere else. It is registered as the ``retarget`` stage config
(:mod:`pandora_data.config`): ``retarget.<field>`` in a manifest's ``[songs.options]`` or on the
command line (``--set retarget.press_depth_m=0.0097``) sets a field, and the built config is what
the runner hashes as the stage's params.
"""

from __future__ import annotations

from dataclasses import dataclass

from pandora_data.config import stage_config

# The defaults with one home (the IK's :class:`~pandora_data.robot.ik.IKOptions` and the MIDI-only
# planner use these too).
DEFAULT_PRESS_DEPTH_M = 0.01  # white-key travel is 10 mm at its front edge
DEFAULT_CLEARANCE_M = 0.03  # hovering fingertips this far above the keys under them
MIN_HAND_GAP_M = 0.155  # forearm-to-forearm y distance; the forearm meshes are ~15 cm wide


@stage_config("retarget")
@dataclass(frozen=True)
class RetargetConfig:
    """Options of the retarget stage (``retarget.<name>`` in a manifest or on the command line).

    Attributes:
        press_depth_m: how far below the key top a pressing fingertip is aimed (m).
        clearance_m: hovering fingertips stay this far above the keys under them (m).
        correction_passes: closed-loop passes after the first, with learnt feed-forward (count).
            Each costs a closed-loop replay. Nocturne, onset F1 of the kept pass averaged over
            press depths 9.7/10/10.3 mm: 0.865 (none), 0.904 (4), 0.905 (7).
        ilc_gain: learning gain on the last pass's tracking errors (1). Nocturne (4 passes): 0.888
            with the errors of every step, 0.896 at 0.8, 0.882 with the errors a step ahead.
        hand_scale: robot / human hand size ratio applied to the human fingertips (1).
        lead_steps: a press is commanded this many control steps before its goal onset (steps).
        hold_steps: a press is held this many control steps past its goal release (steps): a key
            commanded up at step t is already up after step t.
        lead_depth_m: depth below the key top of a press's led steps, before its goal onset
            (m; < 0: above the top):
            a key is sounded only near the bottom of its travel, so a finger this deep is on its
            key without sounding it early. None: the press depth.
        hold_near_m: a hold is extended by ``hold_steps`` only where the hand's next onset in
            that time lies this close (y) to the held key (m); None: always.
        held_plan: also play, in a first closed-loop pass, a plan that holds every note to its goal
            release (``held_hold_steps``, ``held_lead_depth_m`` in place of ``hold_steps`` and
            ``lead_depth_m``); the learning passes continue the better plan. Twinkle, first pass:
            per-step F1 0.737 with today's schedule, 0.889 held; nocturne loses onsets held.
        held_hold_steps, held_lead_depth_m, held_jump_m: that plan's hold (steps), led depth (m)
            and leap distance (m; ``jump_m``).
        splice_plans: with ``held_plan``, also play a plan spliced from the two: the held
            plan, letting go of a hold as the configured plan does only where the configured
            plan's first pass played that hand's next onsets better
            (:func:`~pandora_data.robot.plan.holds_to_cut`); the held plan's pass is then played
            to its end. Kept pass, per-step F1 / onset F1 / coverage off -> on (2026-12-21):
            v10 0.703 / 0.953 / 0.647 -> 0.801 / 0.951 / 0.739, t13 0.653 / 0.901 / 0.529 ->
            0.731 / 0.912 / 0.636 (the spliced plan wins both), twinkle and nocturne unchanged
            (nocturne's spliced pass cannot reach the configured plan's onsets and stops). With
            ``held_jump_m`` 1 (no hold cut for leaps) v10 kept its held plan at 0.822 / 0.936
            and nocturne's held pass fell to 0.598 onset F1.
        splice_rounds: splices made in turn: each later one judges the last spliced plan's
            remaining extra holds against the configured plan's pass (count). Kept pass,
            per-step F1 / onset F1 (wrong onsets), 1 -> 2 rounds (2026-12-22): v10 0.801 /
            0.951 (5) -> 0.817 / 0.943 (3), t13 0.731 / 0.912 (21) -> 0.688 / 0.910, nocturne
            unchanged, for 38 % more CPU on nocturne: the default stays 1.
        min_hand_gap_m: smallest forearm-to-forearm y distance the IK allows (m).
        hover_weight: IK weight of a hovering finger's (human) target against a pressing one's (1).
        transport_speed: forearm travel speed the press schedule leaves time for (m/s). The
            slides' planned commands could go faster (a 20 cm leap in 4 steps, 1 m/s), but
            the hands do not play better for it; per-step F1 / onset F1, kept pass, 0.6 ->
            1.2 -> 1.5 (2026-12-22): nocturne 0.667 / 0.920 -> 0.692 / 0.885 -> 0.646 / 0.858,
            twinkle 0.953 -> 0.961 -> 0.961, t13 0.710 / 0.897 -> 0.719 / 0.883 -> 0.669 /
            0.859, v10 0.820 / 0.945 -> 0.781 / 0.941 -> 0.746 / 0.969: the held keys the
            faster leaps keep are given back by the physics (on onsets).
        jump_m: a hand's next onset this far (y, m) from a key it holds is a leap: the hold is
            cut for the forearm's travel (``transport_speed``).
        leap_reach_m: a hand holding a key before a leap already reaches this far toward the
            onset, so its hold is cut for the travel over the rest of the distance only (m; 0:
            the whole distance). Nocturne (per-step F1 / onset F1 / coverage): 0.667 / 0.920 /
            0.533 at 0, 0.649 / 0.896 / 0.497 at 0.04, 0.650 / 0.856 / 0.500 at 0.08: the
            keys held longer do not stay down while the forearm travels.
        drop_mm: a press whose IK error stays above this is dropped or handed over (mm).
        gate_mm: a finger this far (y) from its key when it should come down waits above (mm).
            Nocturne onset F1: 0.79-0.81 at 8 and 14 mm against 0.838 at 11.
        forearm_mpc: re-plan the forearm commands from the measured slides every step.
        joint_kp: gain on the last step's tracking error of the hand joints (1). Nocturne
            before the lookahead: 0.496 (0), 0.540 (0.3), 0.533 (0.5), 0.472 (1.0).
        wrist_kp: the wrist's gain on its tracking error (1). Its servo is weak (kp 8 N m/rad):
            nocturne 0.839 at 0.3, 0.865 at 0.8.
        joint_ki: gain on the leaky integral (``_INTEGRAL_LEAK`` per step) of the tracking errors
            of the wrists and of the fingers pressing at the next step (1); 0: off. The servos
            lag their commands through a hold (on nocturne a knuckle ~0.15 rad, the weak wrist
            ~0.08 rad short, the fingertip 13-20 mm above its target with the key up), which the
            proportional term alone leaves. One pass (``correction_passes`` 0, ``held_plan``
            off), mean of 5 chorales, nocturne, twinkle, t13 and v10, with
            ``lookahead_hold_down`` (per-step F1 / onset F1 / coverage / wrong onsets per song):
            0.620 / 0.902 / 0.51 / 11.2 at 0, 0.645 / 0.899 / 0.54 / 14.2 at 0.3; integrating
            every finger instead, 0.637 / 0.876 / 0.54 / 20.0 (ki 0.2, leak 0.8, no hold-down); the
            wrists alone 0.628 / 0.892 / 0.53 / 16.0 (the same). With the stage's learning passes
            and held plan it lowers twinkle 0.935 -> 0.914 (the learnt feed-forward corrects the
            same errors), so the stage keeps it off; the corpus preset (one pass) turns it on.
        lookahead: before each press, play the next steps on a copy of the physics with a few
            corrections and keep the best.
        lookahead_release: the lookahead also tries letting go of the notes a hand holds when
            one of its fingers is about to press (kept only where its rollout plays better).
            Kept pass, per-step F1 / onset F1 off -> on: t13 0.559 / 0.889 -> 0.596 / 0.902,
            v10 0.653 / 0.969 -> 0.724 / 0.930 (the held plan now wins), nocturne 0.646 / 0.918
            -> 0.648 / 0.924, twinkle unchanged; t13 costs a third more CPU.
        relook_all: every pass's lookahead decides at every step. Off, a pass after the first
            keeps the corrections of the pass before and decides only where that pass missed or
            sounded a wrong onset: cheaper, but on nocturne (hold_steps 0) the learning passes
            then went 0.839 -> 0.824 -> 0.823 onset F1 with wrong onsets 9 -> 20 -> 26. With
            exact rollouts (2026-12-21), off costs a fifth less and loses: twinkle, nocturne,
            t13, v10 per-step F1 / onset F1 0.729 / 0.939 -> 0.687 / 0.916 on average.
        patience: stop the passes once this many in a row did not beat the best (count). With
            the lookahead release, 2 stops v10 and twinkle two passes early and changes no kept
            pass of the demo and fixture songs (4 never stopped early). Nocturne at 10.3 mm with
            2 stopped after two learning passes worse than the first and kept 0.871 onset F1;
            with 1, at 9.7 / 10.3 mm it kept 0.847 / 0.871 (0.881 at 9.7 mm with all passes).
        hold_tol_mm: let go of a hold only where the plan's IK (forearms free) leaves its
            fingertip this far from its key (mm; :func:`~pandora_data.robot.plan.infeasible_holds`),
            with ``jump_m`` large so that leaps alone cut nothing; None: off. It trades onsets for
            holds: nocturne's first pass (per-step F1 / onset F1) 0.575 / 0.877 off, 0.648 / 0.807
            at 6 mm with ``jump_m`` 1, so the stage's defaults keep it off; the corpus preset
            (one pass, legato chorales) turns it on (:mod:`pandora_data.music.corpus`).
        lookahead_hold_down: where a held key bounces (comes up and sounds again under its
            finger: a wrong onset), the lookahead also tries pressing that finger deeper
            (``_LOOK_DEEPER_M``) before lifting it off, which would end the note. One pass
            (``correction_passes`` 0, ``held_plan`` off, ``joint_ki`` 0), mean of the 9 songs
            above (per-step F1 / onset F1 / wrong onsets per song): off 0.606 / 0.890 / 12.0,
            on 0.620 / 0.902 / 11.2 (higher per-step F1 on 8 of 9). With the stage's defaults
            otherwise (kept pass): twinkle 0.935 / 1.000 unchanged, v10 0.653 / 0.955 -> 0.826 /
            0.940 (the held plan now wins), t13 0.587 / 0.886 -> 0.559 / 0.891, nocturne 0.648 /
            0.924 -> 0.618 / 0.903: the plan and pass the stage keeps flip, so the stage keeps it
            off; the corpus preset turns it on.
        lookahead_timing: the lookahead also scores its rollouts on RoboPianist's per-step F1
            (below the onsets: an onset won or a wrong one avoided always counts for more), also
            corrects windows whose onsets all went well where their keys are off the goal, and
            tries two timing corrections where the base rollout shows a key off its goal: a
            press led before its goal onset comes down one step later, and a key the plan lets
            go while its goal still holds it is held one more step (again at the next step,
            while the rollouts favour it). Stage defaults, kept pass, per-step F1 / onset F1 /
            wrong onsets off -> on (2026-12-21): twinkle 0.935 / 1.000 / 0 -> 0.953 / 1.000 / 0,
            nocturne 0.631 / 0.917 / 7 -> 0.666 / 0.920 / 4, t13 0.568 / 0.895 / 28 -> 0.653 /
            0.901 / 24, v10 0.767 / 0.936 / 4 -> 0.703 / 0.953 / 9 (the configured plan now wins
            the first pass over the held one), for 43 % more CPU. In the corpus preset (one
            pass) on 6 chorales 0.712 / 0.850 -> 0.729 / 0.844 for 41 % more: the preset keeps
            it off.
        nominal_passes: open-loop replays of the kept plan after the first, each with a
            feed-forward learnt from the last one's tracking errors
            (:func:`~pandora_data.robot.retargeter.learn_nominal`): the episode's
            ``action.nominal`` is the best of them (count; 0: the plan's IK action as it is).
        nominal_gain: the learning gain between those replays (1: the whole last error).
            Kept nominal, per-step F1 / onset F1, 0.5 over 4 replays against 1 over 2: v10
            0.769 / 0.815 against 0.740 / 0.776, chorales bwv269 0.607 / 0.612 against 0.584 /
            0.579 and bwv347 0.570 / 0.629 against 0.580 / 0.617, nocturne 0.595 / 0.735
            against 0.604 / 0.736 (1 over 8: 0.604 at the second, then 0.56-0.59).
        nominal_onset_slack: a learnt nominal is kept only while its note-onset F1 is no more
            than this below the plain plan's (its per-step F1 decides among those).
        start_from_nominal: learn each plan's nominal before its first closed-loop pass and
            start that pass (and the learning passes after it) from the nominal's feed-forward;
            the residual ``action - action.nominal`` is then the feedback alone. Off: the
            nominal is learnt for the kept plan after the passes. The corpus preset's one pass
            on 9 chorales (2026-12-22): per-step F1 / onset F1 0.691 / 0.848 -> 0.731 / 0.861
            (per-step F1 higher on all 9, onset F1 on 6). With the defaults nocturne's first pass
            rises (0.595 / 0.865 -> 0.634 / 0.880) but its kept pass ends where it did (0.664 /
            0.915 against 0.667 / 0.920) for 10 % more CPU: the learning passes learn one anyway.
    """

    press_depth_m: float = DEFAULT_PRESS_DEPTH_M
    clearance_m: float = DEFAULT_CLEARANCE_M
    correction_passes: int = 4
    ilc_gain: float = 0.5
    hand_scale: float = 1.0
    lead_steps: int = 1
    hold_steps: int = -1
    lead_depth_m: float | None = None
    hold_near_m: float | None = None
    held_plan: bool = True
    held_hold_steps: int = 1
    held_lead_depth_m: float | None = -0.005
    held_jump_m: float = 0.12
    splice_plans: bool = True
    splice_rounds: int = 1
    min_hand_gap_m: float = MIN_HAND_GAP_M
    hover_weight: float = 0.2
    transport_speed: float = 0.6
    leap_reach_m: float = 0.0
    jump_m: float = 0.06
    drop_mm: float = 8.0
    gate_mm: float = 11.0
    forearm_mpc: bool = True
    joint_kp: float = 0.3
    wrist_kp: float = 0.8
    joint_ki: float = 0.0
    lookahead: bool = True
    lookahead_release: bool = True
    relook_all: bool = True
    patience: int = 2
    hold_tol_mm: float | None = None
    lookahead_hold_down: bool = False
    lookahead_timing: bool = True
    nominal_passes: int = 4
    nominal_gain: float = 0.5
    nominal_onset_slack: float = 0.03
    start_from_nominal: bool = False

    def validate(self) -> None:
        """Raises ValueError naming the first option out of its range."""
        checks = {
            "press_depth_m": 0.0 <= self.press_depth_m <= 0.03,
            "clearance_m": 0.0 <= self.clearance_m <= 0.1,
            "correction_passes": 0 <= self.correction_passes <= 50,
            "ilc_gain": 0.0 <= self.ilc_gain <= 2.0,
            "patience": self.patience >= 1,
            "hand_scale": 0.5 <= self.hand_scale <= 2.0,
            "lead_steps": 0 <= self.lead_steps <= 5,
            "hold_steps": -5 <= self.hold_steps <= 5,
            "lead_depth_m": self.lead_depth_m is None or -0.03 <= self.lead_depth_m <= 0.03,
            "hold_near_m": self.hold_near_m is None or self.hold_near_m >= 0.0,
            "splice_rounds": 1 <= self.splice_rounds <= 5,
            "held_hold_steps": -5 <= self.held_hold_steps <= 5,
            "held_jump_m": self.held_jump_m >= 0.0,
            "held_lead_depth_m": self.held_lead_depth_m is None
            or -0.03 <= self.held_lead_depth_m <= 0.03,
            "min_hand_gap_m": 0.0 <= self.min_hand_gap_m <= 0.5,
            "hover_weight": 0.0 <= self.hover_weight <= 10.0,
            "transport_speed": self.transport_speed >= 0.0,
            "drop_mm": self.drop_mm >= 0.0,
            "jump_m": self.jump_m >= 0.0,
            "leap_reach_m": self.leap_reach_m >= 0.0,
            "gate_mm": self.gate_mm >= 0.0,
            "joint_kp": 0.0 <= self.joint_kp <= 5.0,
            "wrist_kp": 0.0 <= self.wrist_kp <= 5.0,
            "joint_ki": 0.0 <= self.joint_ki <= 2.0,
            "hold_tol_mm": self.hold_tol_mm is None or self.hold_tol_mm > 0.0,
            "nominal_passes": 0 <= self.nominal_passes <= 20,
            "nominal_gain": 0.0 <= self.nominal_gain <= 2.0,
            "nominal_onset_slack": 0.0 <= self.nominal_onset_slack <= 1.0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"retarget.{bad[0]} = {getattr(self, bad[0])!r} is out of range; "
                             "see RetargetConfig in pandora_data/robot/config.py")
