"""The corrected expert's closed-loop controller: what it does between the planned action and
RoboPianist's physics at every step of the replay (see :mod:`pandora_data.robot.retargeter`).

:class:`ClosedLoopExpert` is the ``controller`` of :func:`pandora_data.robot.env.replay`: forearm
MPC from the measured slide state, stiffer joint servos (the last tracking error and a leaky
integral of it, for the wrists and the pressing fingers), a press gate, online fixes from the
contacts, and a physics lookahead on a copy of the MuJoCo state
(:class:`~pandora_data.robot.sim.MjView`) that chooses between corrections before each press.
:class:`ContactMap` tells which finger and which key each geom belongs to.
"""

from __future__ import annotations

import numpy as np

from pandora_data import schema
from pandora_data.metrics import ONSET_TOLERANCE_STEPS, robopianist_prf
from pandora_data.robot.action import FOREARM_ACTIONS
from pandora_data.robot.env import as_stored
from pandora_data.robot.schedule import press_starts, step_before

_GATE_LIFT_M = 0.03
# Per step, the tracking-error integral keeps this share of its last value: a constant error e
# adds up to e / (1 - 0.6) = 2.5 e, and an old one is forgotten within ~3 steps (0.15 s). One pass,
# 9 songs (retarget.joint_ki): 0.8 at ki 0.2 gave per-step F1 / onset F1 0.644 / 0.888 with 16.1
# wrong onsets per song, 0.6 at 0.3 0.645 / 0.899 / 14.2, 0.5 at 0.4 0.648 / 0.889 / 18.3.
_INTEGRAL_LEAK = 0.6
# Rollout length: a press led two steps ahead, its onset and the tolerance after it.
LOOKAHEAD_STEPS = 5
_DECIDE_AHEAD = 2  # corrections are chosen for the presses starting 1 and 2 steps ahead
_LOOK_DEEPER_M = 0.005
_LOOKAHEAD_ROUNDS = 2
# With ``retarget.lookahead_timing`` a rollout's per-step F1 (summed over its at most
# LOOKAHEAD_STEPS steps) counts this much: less in all than one onset.
_STEP_WEIGHT = 1.0 / (LOOKAHEAD_STEPS + 1)
_LOOK_LIFT_M = 0.02
_FINGERS_PER_HAND = 5
_MPC_STEPS = 12  # forearm MPC horizon (0.6 s: longer than the servo's settling time)
_ONLINE_LIFT_M = 0.02  # within a pass: lift a finger touching a key it must not play
_ONLINE_SHIFT_M = 0.003
_ONLINE_DEEPER_M = 0.004  # within a pass: press deeper while the key is not yet down


class ContactMap:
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

    def touches(self, view) -> list[tuple[int, int]]:
        """(key, finger) pairs in contact now, from a :class:`~pandora_data.robot.sim.MjView`."""
        g1, g2 = view.contacts()
        out = []
        for a, b in ((g1, g2), (g2, g1)):
            hit = (self.key[a] >= 0) & (self.finger[b] >= 0)
            out += list(zip(self.key[a][hit].tolist(), self.finger[b][hit].tolist(), strict=True))
        return out


_FINGER_OF_LINK = {"th": 0, "ff": 1, "mf": 2, "rf": 3, "lf": 4}


class ClosedLoopExpert:
    """Closed-loop corrector around the planned expert action (RoboPianist ``replay`` hook).

    Before step k it (a) re-plans the forearm commands from the measured slide positions and
    velocities (:func:`pandora_data.robot.servo.mpc_command`; fingers dragging on keys and the
    wrist's reaction push the slides off the open-loop plan), (b) adds ``joint_kp`` (the wrist:
    ``wrist_kp``) times the last step's tracking error to the other actuators (a stiffer servo:
    the abduction servos are weak, a finger brushing a key is deflected by it, and the keys under
    the fingers push the wrist back up), and (c) re-solves the IK of step k's
    targets when the last step showed trouble: a finger touching a key it must not play is
    lifted (or, when it presses a neighbour, pushed toward its own key), a finger about to press
    while not over its key (predicted from its velocity) waits above the keys, a finger whose key
    is late going down is pressed deeper. It records each step's tracking error
    (``tracking_error``), from which the next pass learns a feed-forward (``feedforward``).

    With ``retarget.lookahead`` on, the step before each press it also plays the next
    ``LOOKAHEAD_STEPS`` steps on a copy of the physics (:class:`~pandora_data.robot.sim.MjView`)
    with each of a few corrections of the pressing fingers (press deeper, aim off by the
    lateral error the plain rollout showed, press one step earlier, do not wait above a key)
    and keeps the one whose rollout plays the most onsets with the fewest wrong ones.

    Args:
        ik: the :class:`~pandora_data.robot.ik.HandsIK` the plan was solved with.
        targets, led, clear: the plan's (T, 10, 3) targets (m), press schedule and clear mask.
        goal: (T, 89) the goal roll. q_plan: (T, nq) the plan's IK. cmap: a :class:`ContactMap`.
        cfg: the :class:`~pandora_data.robot.config.RetargetConfig` (gains, gate, lookahead).
        plan_actions: (T, 45) the plan's open-loop action.
        arm: the forearm MPC's ``(terms, servos, lo, hi)``, or None (open-loop forearms).
        feedforward: (T, 44) learnt feed-forward added to the hand commands, or None.
        memo: answers shared with other passes over the same plan (online IK, MPC laws).
        corrections: a pass before's chosen corrections to start from, or None.
        decide_at: (T,) bool, the steps whose lookahead decides (None: every step).
    """

    def __init__(self, ik, targets, led, goal, q_plan, cmap, cfg, plan_actions,
                 clear=None, arm=None, feedforward=None, memo: dict | None = None,
                 corrections: tuple[np.ndarray, ...] | None = None,
                 decide_at: np.ndarray | None = None):
        from pandora_data.robot.action import _action_map

        self.ik, self.targets, self.led, self.clear = ik, targets, led, clear
        self.goal = goal[:, :schema.NUM_KEYS] > 0.5
        self.q_plan = q_plan
        self.mat, self.lo, self.hi = _action_map(ik.scene)
        # The replay clips the planned action to the action bounds and rounds it to the stored
        # precision before handing it over (:func:`~pandora_data.robot.env.replay`): so do the
        # rollouts, or they would start from a different command and drift from the episode.
        self.plan = np.array(plan_actions, dtype=np.float64)
        self.plan[:, :schema.ACTION_DIM - 1] = np.clip(self.plan[:, :schema.ACTION_DIM - 1],
                                                       self.lo, self.hi)
        self.plan = as_stored(self.plan)
        self.cmap = cmap
        # Answers that depend on the plan only (online IK re-solves, forearm MPC laws), shared
        # by the rollouts and by every pass over the same plan.
        self.memo = {} if memo is None else memo
        n = len(targets)
        self.want = q_plan @ self.mat.T
        # Per hand actuator, the gain on its last tracking error: the wrist's own (see
        # ``retarget.wrist_kp``), the others' ``joint_kp``.
        # Per hand actuator, whether it is a wrist's and its finger (0-9; -1: wrist or forearm).
        named = [(h, name) for h, hand in enumerate(ik.scene.actuator_names) for name in hand]
        self.actuator_wrist = np.array(["_A_WRJ" in name for _, name in named])
        digits = [(h, _FINGER_OF_LINK.get(name.rsplit("_A_", 1)[-1][:2].lower()))
                  for h, name in named]
        self.actuator_finger = np.array([-1 if d is None else h * _FINGERS_PER_HAND + d
                                         for h, d in digits])
        self.kp = np.where(self.actuator_wrist, cfg.wrist_kp, cfg.joint_kp)
        self.ki = cfg.joint_ki
        # Learnt between passes (:func:`pandora_data.robot.ilc.learn_feedforward`), added
        # to each step's hand-actuator commands.
        self.feedforward = (np.zeros((n, schema.ACTION_DIM - 1)) if feedforward is None
                            else np.asarray(feedforward, dtype=np.float64))
        # Planned minus measured actuator length after each step of the episode (rad or m).
        self.tracking_error = np.zeros((n, schema.ACTION_DIM - 1))
        self.resolves = 0
        self.gated = 0
        self.chosen = 0
        # Forearm MPC: (terms, servos, lo, hi) from servo_forearm, or None (open-loop plan).
        self.arm_terms, self.servos, self.arm_lo, self.arm_hi = arm if arm else (None,) * 4
        self.gate_m = cfg.gate_mm * 1e-3
        # Every step replaces these arrays and never writes into them, so a shallow copy of
        # the dict is a snapshot (the rollouts take one per step).
        self.state = {
            "joint_corr": np.zeros(schema.ACTION_DIM - 1),
            "joint_int": np.zeros(schema.ACTION_DIM - 1),
            "lift": np.zeros(schema.NUM_FINGERS), "deep": np.zeros(schema.NUM_FINGERS),
            "shift": np.zeros(schema.NUM_FINGERS), "prev_tips": None,
            # RoboPianist resets the hands to q = 0, at rest.
            "arm": np.zeros((2, len(FOREARM_ACTIONS))) if arm else None,
        }
        # The lookahead's chosen corrections (m, m, gate off, steps back), or a pass before's
        # where given. ``back[k, f] = b > 0``: at step k finger f plays the plan of step k - b
        # (its target and clear flag): a press come down later, a hold kept longer.
        self.mod_z = np.zeros((n, schema.NUM_FINGERS))
        self.mod_y = np.zeros((n, schema.NUM_FINGERS))
        self.nogate = np.zeros((n, schema.NUM_FINGERS), dtype=bool)
        self.back = np.zeros((n, schema.NUM_FINGERS), dtype=np.int64)
        if corrections is not None:
            given = [np.array(c) for c in corrections]
            self.mod_z, self.mod_y, self.nogate = given[:3]
            if len(given) > 3:
                self.back = given[3].astype(np.int64)
        # Steps at which the lookahead decides (None: every step).
        self.decide_at = decide_at
        # The last played window (its step, the corrections' version, per-step outcomes with
        # the physics state after each), for the next step's base rollout to continue.
        self._window = None
        self._version = 0
        self.reused = 0
        self.tried = 0  # candidate rollouts
        self.rollout_steps = [0, 0]  # physics steps of the base and of the candidate rollouts
        self.pruned = 0  # candidate rollouts stopped once they could not beat the best
        self.skipped = 0  # candidates that change no step of their window (not played)
        self._steps: list | None = None  # the last completed rollout's steps
        # The candidate rollouts of the last decision: (its step, [(their corrections over the
        # window, their steps)]), for the next decision's candidates (:meth:`_carried`).
        self._candidates_at: tuple[int, list] = (-1, [])
        self.carried = 0  # candidate rollouts that took steps from the decision before's
        self.lookahead = cfg.lookahead
        self.release = cfg.lookahead_release
        self.hold_down = cfg.lookahead_hold_down
        self.timing = cfg.lookahead_timing
        self.view = self.sim = None  # MjViews of the episode's physics, made at its first step
        self.onsets = press_starts(led)
        self.goal_onsets = self.goal & ~step_before(self.goal, fill=False)

    def act(self, k: int, a: np.ndarray, env) -> np.ndarray:
        if k == 0 or self.view is None:  # env.reset() may have recompiled the physics
            from pandora_data.robot.sim import MjView

            self.view = MjView(env)
            self.sim = MjView(env, copy=True) if self.lookahead else None
        if self.sim is not None and k + 1 < len(self.led):
            if self.decide_at is None or self.decide_at[k]:
                self._decide(k)
        return self._act(k, a)

    def observe(self, k: int, env) -> None:
        del env
        self._observe(k, self.view, record=True)

    @property
    def corrections(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The lookahead's chosen corrections of this pass: (dz, dy (T, 10) m, gate off (T, 10),
        steps back (T, 10))."""
        return self.mod_z, self.mod_y, self.nogate, self.back

    def _act(self, k: int, a: np.ndarray) -> np.ndarray:
        st = self.state
        a = np.array(a, dtype=np.float64)
        a[:schema.ACTION_DIM - 1] += st["joint_corr"] + self.feedforward[k]
        if self.arm_terms is not None and st["arm"] is not None:
            for i in range(len(FOREARM_ACTIONS)):
                h, j = divmod(i, 2)
                c0, gain = self._mpc_law(k, i)
                a[FOREARM_ACTIONS[i]] = np.clip(c0 + gain @ st["arm"][:, i],
                                                self.arm_lo[h, j], self.arm_hi[h, j])
        lift = np.where(self.nogate[k] & (st["lift"] == _GATE_LIFT_M), 0.0, st["lift"])
        dz = lift - st["deep"] + self.mod_z[k]
        dy = st["shift"] + self.mod_y[k]
        back = self.back[k]
        if dz.any() or dy.any() or back.any():
            a[:schema.ACTION_DIM - 1] += self._resolve(k, dz, dy, back)
            self.resolves += 1
        a[:schema.ACTION_DIM - 1] = np.clip(a[:schema.ACTION_DIM - 1], self.lo, self.hi)
        return as_stored(a)  # what the replay applies (and stores), in the rollouts too

    def _mpc_law(self, k: int, i: int) -> tuple[float, np.ndarray]:
        """Forearm action i's MPC law at step k (:func:`~pandora_data.robot.servo.mpc_law`)."""
        key = ("mpc", k, i)
        law = self.memo.get(key)
        if law is None:
            from pandora_data.robot.servo import mpc_law

            h, j = divmod(i, 2)
            end = min(k + _MPC_STEPS, len(self.arm_terms[0]))
            law = mpc_law(self.servos[h][j], *(self.arm_terms[t, k:end, i] for t in range(3)))
            self.memo[key] = law
        return law

    def _resolve(self, k: int, dz: np.ndarray, dy: np.ndarray,
                 back: np.ndarray | None = None) -> np.ndarray:
        """Action change of step k's IK with its targets moved by dz (up) and dy (m), and the
        fingers with ``back[f] = b > 0`` given the target and clear flag of step k - b.

        The IK starts from the plan's pose of the step, so the same request always has the
        same answer: it is solved once (rollouts and later passes ask again).
        """
        swapped = np.zeros(0, dtype=np.int64) if back is None else np.nonzero(back)[0]
        key = (k, dz.tobytes(), dy.tobytes(), back.tobytes() if len(swapped) else b"")
        out = self.memo.get(key)
        if out is None:
            tg = self.targets[k].copy()
            clear = None if self.clear is None else self.clear[k].copy()
            if len(swapped):
                src = k - back[swapped]
                tg[swapped] = self.targets[src, swapped]
                if clear is not None:
                    clear[swapped] = self.clear[src, swapped]
            tg[:, 2] += dz
            tg[:, 1] += dy
            self.ik.reset(self.q_plan[k])
            q, _ = self.ik.solve(tg, clear=clear)
            out = self.mat @ (q - self.q_plan[k])
            self.memo[key] = out
        return out

    def _observe(self, k: int, view, record: bool, active: np.ndarray | None = None) -> None:
        from pandora_data.piano import geometry

        st = self.state
        lengths = view.lengths()
        if self.arm_terms is not None:
            vel = view.velocities()
            st["arm"] = np.stack([lengths[FOREARM_ACTIONS], vel[FOREARM_ACTIONS]])
        error = self.want[k] - lengths
        # A finger playing another step's plan (``back``) is not tracking this step's: its
        # error neither corrects the next command nor teaches the feed-forward.
        if self.back[k].any():
            swapped = self.actuator_finger >= 0
            swapped[swapped] = self.back[k][self.actuator_finger[swapped]] > 0
            error[swapped] = 0.0
        if record:
            self.tracking_error[k] = error
        n = len(self.goal)
        nxt = min(k + 1, n - 1)
        if self.kp.any() or self.ki:
            # Stiffer finger and wrist servos: the next command adds the tracking error of this
            # step (fingers brushing keys and each other, the weak abduction servos, the keys
            # pushing the wrist back up while the thumb presses).
            corr = self.kp * error
            if self.ki:
                # An error that persists (a held key pushing its finger up, the wrist sagging)
                # is integrated away, where it matters: the wrists and the fingers pressing at
                # the next step. Any other finger's integral restarts from zero, so none winds
                # up while hovering or carries a press's error into the next one.
                on = self.actuator_wrist | np.where(self.actuator_finger >= 0,
                                                    self.led[nxt][self.actuator_finger] >= 0,
                                                    False)
                st["joint_int"] = np.where(on, _INTEGRAL_LEAK * st["joint_int"] + error, 0.0)
                corr = corr + self.ki * st["joint_int"]
            corr[FOREARM_ACTIONS] = 0.0
            st["joint_corr"] = corr
        allowed = self.goal[k] | self.goal[nxt]
        touches = self.cmap.touches(view)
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
        active = view.activation() if active is None else active
        tips = view.tips()
        prev_tips = st["prev_tips"]
        ahead = tips[:, 1] + (tips[:, 1] - prev_tips[:, 1]) if prev_tips is not None else tips[:, 1]
        st["prev_tips"] = tips
        for f in range(schema.NUM_FINGERS):
            key = self.led[nxt, f]
            if key < 0 or active[key]:
                continue
            # Not over its key yet (the hand is still on its way): wait above the keys rather
            # than come down on a neighbour.
            if self.gate_m > 0 and abs(ahead[f] - g.center[key, 1]) > self.gate_m:
                lift[f] = _GATE_LIFT_M
                if record:
                    self.gated += 1
            elif self.goal[min(k, n - 1), key]:
                deep[f] = _ONLINE_DEEPER_M
        st["lift"], st["shift"], st["deep"] = lift, shift, deep

    def _rollout(self, k: int, base: bool = False, bound: float | None = None,
                 ref: list | None = None, start: int | None = None
                 ) -> tuple[float, list[np.ndarray], set[int], set[int], bool, bool]:
        """Plays steps k.. on the physics copy.

        With ``base`` (the uncorrected rollout of each step), the window is kept, and the next
        step's base rollout reuses it where nothing changed in between: the physics is
        deterministic (the copy steps exactly as the environment does), so when the real step
        k went as its rollout predicted (the base rollout's, or that of the correction chosen
        at k), the rollout from k + 1 equals that window's last steps plus one more step.

        With ``bound`` (a candidate's rollout, which is kept only if it scores above the best so
        far), the rollout stops as soon as its score can no longer exceed ``bound``: a sounded
        key stays sounded and a goal onset whose tolerance has passed stays missed, so the
        onsets still reachable minus the wrong ones already sounded bound the final score. Its
        returned score is then that bound (at most ``bound``), which changes no choice.

        With ``ref`` (the steps of a rollout from k whose corrections equal this one's before
        step ``start``), steps k .. start - 1 are taken from it and the physics and controller
        resume from its state after step start - 1: those steps would play the same. A
        candidate also takes the steps of a candidate rolled out at the decision before
        (:meth:`_carried`) where that gives more of them.

        Returns:
            (onsets hit minus wrong onsets, or the bound it stopped at; fingertips after each
            step k..; the fingers that touched the wrongly sounded keys; those of them whose
            held key bounced; whether the window went perfectly), as :meth:`_score`.
        """
        sim = self.sim
        end = self._window_end(k)
        goals = self._goal_window(k, end)
        if bound is not None:
            best = self._best_possible(k, end, goals)
            if best <= bound:
                return best, [], set(), set(), False, False
        saved = dict(self.state)
        resolves = self.resolves
        steps = self._reuse(k) if base else None
        if steps is None:
            steps = ref[:start - k] if ref is not None and start is not None and start > k else []
            if not base:
                carried = self._carried(k, end)
                if len(carried) > len(steps):
                    steps = carried
                    self.carried += 1
            if steps:
                self._resume(steps[-1][2])
            else:
                sim.load()
        for s in range(k + len(steps), end):
            # The key states before the step are those after the last one played (or resumed
            # from).
            before = steps[-1][4] if steps else sim.activation()
            self.rollout_steps[int(not base)] += 1
            sim.step(self._act(s, self.plan[s]))
            after = sim.activation()
            self._observe(s, sim, record=False, active=after)
            new = np.nonzero(after & ~before)[0]
            touches = self.cmap.touches(sim) if len(new) else []
            played = [(s, int(key), {f for kk, f in touches if kk == key}) for key in new]
            snap = (sim.data.qpos.copy(), sim.data.qvel.copy(), dict(self.state),
                    sim.state())
            steps.append((played, sim.tips(), snap, self._step_f1(s, after), after))
            if bound is not None and s + 1 < end:
                reachable = self._reachable(goals, steps, s, end)
                if reachable <= bound:
                    self._keep_candidate(k, end, steps)
                    self.state = saved
                    self.resolves = resolves
                    self.pruned += 1
                    return reachable, [], set(), set(), False, False
        if base:
            self._window = (k, self._version, steps)
        else:
            self._keep_candidate(k, end, steps)
        self.state = saved
        self.resolves = resolves
        self._steps = steps
        return self._score(k, end, steps)

    def _keep_candidate(self, k: int, end: int, steps: list) -> None:
        """Keeps a candidate's rollout from k (its steps and its corrections over k .. end - 1)
        for the candidates of the decision at k + 1 (:meth:`_carried`)."""
        if self._candidates_at[0] != k:
            self._candidates_at = (k, [])
        rows = tuple(a[k:end].copy() for a in self.corrections)
        self._candidates_at[1].append((rows, steps))

    def _carried(self, k: int, end: int) -> list:
        """Steps k .. of a candidate rolled out at the decision before (from k - 1) that this
        rollout would play the same (none: an empty list).

        Such a rollout started from the state the real step k - 1 started from. Where it gave
        step k - 1 the corrections the real step was given, and its physics and controller
        after that step are the real ones now (checked, as :meth:`_reuse` does), each of its
        later steps whose corrections equal this rollout's (every step before it too) plays
        the same here: the physics is deterministic and a step depends on the state before it
        and its own corrections only. The candidates of successive decisions overlap (a press
        two steps ahead is decided on again one step ahead, where pressing it deeper or
        earlier changes the same steps), so most of their window is already played.
        """
        at, kept = self._candidates_at
        if at != k - 1 or not kept:
            return []
        now = self.corrections
        here = tuple(a[k - 1:end] for a in now)
        data = self.view.data
        best: list = []
        for rows, steps in kept:
            n = min(len(steps), len(here[0]))
            if n <= len(best) + 1:
                continue
            same = np.ones(n, dtype=bool)
            for a, b in zip(rows, here, strict=True):
                same &= (a[:n] == b[:n]).reshape(n, -1).all(axis=1)
            m = int(np.argmin(same)) if not same.all() else n  # steps from k - 1 alike
            if m - 1 <= len(best):
                continue
            qpos, qvel, state = steps[0][2][:3]
            if not (np.array_equal(qpos, data.qpos) and np.array_equal(qvel, data.qvel)
                    and _same_state(state, self.state)):
                continue
            best = steps[1:m]
        return best

    def _resume(self, snap: tuple) -> None:
        """Puts the physics copy and the controller in a rollout step's recorded state."""
        self.sim.restore(snap[3])
        self.state = dict(snap[2])

    def _first_change(self, saved: tuple[np.ndarray, ...], k: int, end: int) -> int | None:
        """The first step in k .. end - 1 whose corrections differ from ``saved`` (None: none)."""
        now = (self.mod_z, self.mod_y, self.nogate, self.back)
        rows = np.zeros(end - k, dtype=bool)
        for a, b in zip(now, saved, strict=True):
            rows |= (a[k:end] != b[k:end]).any(axis=1)
        hit = np.flatnonzero(rows)
        return int(k + hit[0]) if len(hit) else None

    def _reuse(self, k: int) -> list | None:
        """The last window's steps from k on (the base rollout of step k - 1, or its chosen
        correction's), with the copy at its end, if still valid."""
        if self._window is None:
            return None
        start, version, steps = self._window
        if start != k - 1 or version != self._version or len(steps) < 2:
            return None
        qpos, qvel, state = steps[0][2][:3]
        data = self.view.data
        if not (np.array_equal(qpos, data.qpos) and np.array_equal(qvel, data.qvel)
                and _same_state(state, self.state)):
            return None
        self._resume(steps[-1][2])
        self.reused += 1
        return steps[1:]

    def _window_end(self, k: int) -> int:
        """The step a rollout from k stops before."""
        return min(k + LOOKAHEAD_STEPS, len(self.goal))

    def _goal_window(self, k: int, end: int) -> list[tuple[int, int]]:
        """(step, key) of the goal onsets a rollout from k to ``end`` is scored on."""
        tol = ONSET_TOLERANCE_STEPS
        return [(int(t) + k + 1, int(key))
                for t, key in np.argwhere(self.goal_onsets[k + 1:max(end - tol, k + 1)])]

    def _wrong(self, played: list[tuple[int, int]]) -> list[tuple[int, int]]:
        """The sounded (step, key) onsets that match no goal onset within the tolerance."""
        tol = ONSET_TOLERANCE_STEPS
        return [(ps, pk) for ps, pk in played
                if not self.goal_onsets[max(ps - tol, 0):ps + tol + 1, pk].any()]

    def _reachable(self, goals: list[tuple[int, int]], steps: list, s: int, end: int) -> float:
        """The best score a rollout can still reach after playing its ``steps`` up to step s:
        the goal onsets hit or still within reach of a later step, minus the wrong onsets (and,
        with ``lookahead_timing``, the per-step part: the steps played, then every
        later one perfect)."""
        tol = ONSET_TOLERANCE_STEPS
        played = [(ps, pk) for step in steps for ps, pk, _ in step[0]]
        reach = sum(t + tol > s or any(key == pk and abs(ps - t) <= tol for ps, pk in played)
                    for t, key in goals)
        out = reach - len(self._wrong(played))
        if self.timing:
            out += _STEP_WEIGHT * (sum(step[3] for step in steps) + end - 1 - s)
        return out

    def _best_possible(self, k: int, end: int, goals: list[tuple[int, int]]) -> float:
        """The score of a perfect rollout from k to ``end``."""
        return len(goals) + (_STEP_WEIGHT * (end - k) if self.timing else 0.0)

    def _step_f1(self, s: int, active: np.ndarray) -> float:
        """RoboPianist's F1 of step s's key states (1 where neither the goal nor the keys have
        anything down)."""
        return robopianist_prf(active[None], self.goal[s][None])["f1"]

    def _score(self, k: int, end: int, steps: list
               ) -> tuple[float, list[np.ndarray], set[int], set[int], bool, bool]:
        """A rollout's outcome: (onsets hit minus wrong onsets (with ``lookahead_timing``,
        plus :data:`_STEP_WEIGHT` times the sum of the steps' per-step F1), fingertips after
        each step, the fingers that touched a wrongly sounded key, those of them whose wrong
        onset was the key they hold (it bounced: came up and went down again under the
        finger), whether the window's onsets went perfectly, whether every step's keys matched
        the goal)."""
        played = [(ps, pk) for step in steps for ps, pk, _ in step[0]]
        touched = {(ps, pk): fs for step in steps for ps, pk, fs in step[0]}
        tips = [step[1] for step in steps]
        tol = ONSET_TOLERANCE_STEPS
        goals = self._goal_window(k, end)
        hits = sum(any(key == pk and abs(ps - t) <= tol for ps, pk in played)
                   for t, key in goals)
        wrong = self._wrong(played)
        culprits = set().union(*(touched[w] for w in wrong)) if wrong else set()
        bouncers = {f for w in wrong for f in touched[w] if self.led[w[0], f] == w[1]}
        tips += [tips[-1]] * (LOOKAHEAD_STEPS - len(tips))
        step_f1 = [step[3] for step in steps]
        score = hits - len(wrong) + (_STEP_WEIGHT * sum(step_f1) if self.timing else 0.0)
        return (score, tips, culprits, bouncers, hits == len(goals) and not wrong,
                min(step_f1, default=1.0) >= 1.0)

    def _decide(self, k: int) -> None:
        """Chooses corrections for the fingers that start pressing at steps k + 1 and k + 2.

        With ``retarget.lookahead_timing`` the rollouts are scored on the per-step F1 as well
        (below the onsets) and the timing corrections are offered too; a window whose onsets
        all went well is then still corrected where its key states are off the goal.
        """
        from pandora_data.piano import geometry

        g = geometry()
        base, tips, culprits, bouncers, perfect, steps_ok = self._rollout(k, base=True)
        if perfect and (steps_ok or not self.timing):
            return
        todo = []
        if not perfect:
            starting = set()
            for ahead in range(1, _DECIDE_AHEAD + 1):
                o = k + ahead
                if o >= len(self.led):
                    break
                fingers = np.nonzero(self.onsets[o])[0]
                if not len(fingers):
                    continue
                starting |= set(fingers.tolist())
                span = slice(k, min(o + 2, len(self.led)))
                err_y = tips[ahead][fingers, 1] - g.center[self.led[o, fingers], 1]
                todo += self._candidates(k, o, fingers, span, err_y)
                todo += self._release_holds(k, o, fingers)
            todo += self._silence_wrong(k, culprits - starting, bouncers - starting)
        if self.timing:
            todo += self._timing(k, [step[4] for step in self._steps])  # the base's key states
        self._greedy(k, todo, base)

    def _greedy(self, k: int, todo: list, base: float) -> None:
        """Chooses the best single correction of ``todo`` by its rollout from k (over the base
        score ``base``), then the others on top of it while they help (``_LOOKAHEAD_ROUNDS``)."""
        best = base
        # The best rollout so far: a candidate replays only from the first step it changes.
        # One that changes no step of the window would replay the best exactly and cannot beat
        # it, so it is not played at all.
        ref = self._steps
        end = self._window_end(k)
        for _ in range(_LOOKAHEAD_ROUNDS):
            best_fn = None
            for fn in todo:
                saved = (self.mod_z.copy(), self.mod_y.copy(), self.nogate.copy(),
                         self.back.copy())
                fn()
                self.tried += 1
                start = self._first_change(saved, k, end)
                if start is not None:
                    score = self._rollout(k, bound=best, ref=ref, start=start)[0]
                    if score > best:
                        best, best_fn, best_steps = score, fn, self._steps
                else:
                    self.skipped += 1
                self.mod_z, self.mod_y, self.nogate, self.back = saved
            if best_fn is None:
                break
            best_fn()
            ref = best_steps
            todo.remove(best_fn)
            self.chosen += 1
            self._version += 1
            # The step is played with these corrections: the next step's base rollout continues
            # this one, as it would the base rollout's.
            self._window = (k, self._version, ref)

    def _candidates(self, k: int, o: int, fingers: np.ndarray, span: slice, err_y: np.ndarray):
        """Corrections of ``fingers``, whose presses start at step o (> k), as closures."""

        def deeper():
            self.mod_z[o:span.stop, fingers] -= _LOOK_DEEPER_M

        def aim():
            self.mod_y[span, fingers] -= err_y

        def earlier():
            self.mod_z[o - 1, fingers] += (self.targets[o, fingers, 2]
                                           - self.targets[o - 1, fingers, 2])
            self.mod_y[o - 1, fingers] += (self.targets[o, fingers, 1]
                                           - self.targets[o - 1, fingers, 1])

        def no_wait():
            self.nogate[span, fingers] = True

        return [deeper, aim, earlier, no_wait]

    def _timing(self, k: int, active: list[np.ndarray]) -> list:
        """Timing corrections (``retarget.lookahead_timing``) for steps k + 1 and k + 2, where
        the base rollout's key states (``active``, after each step from k) are off the goal:
        presses led before their goal onset whose key is already down come down one step later
        (the finger plays the step before's approach), and per hand the keys its fingers let go
        of while the goal still holds them, and which are up, are held one more step (the
        finger plays its last press step again; a hold so extended can be extended again at
        the next step)."""
        out = []
        n = len(self.led)
        for ahead in range(1, min(_DECIDE_AHEAD + 1, len(active))):
            o = k + ahead
            if o >= n:
                break
            down = active[ahead]
            later = [f for f in np.nonzero(self.onsets[o])[0]
                     if down[self.led[o, f]] and not self.goal[o, self.led[o, f]]
                     and not self.back[o, f]]
            if later:
                out.append(self._set_back(o, np.array(later), np.ones(len(later), np.int64)))
            for h in range(2):
                fingers, steps = [], []
                for f in range(h * _FINGERS_PER_HAND, (h + 1) * _FINGERS_PER_HAND):
                    if self.led[o, f] >= 0 or self.back[o, f]:
                        continue
                    src = o - 1 - self.back[o - 1, f]
                    key = self.led[src, f]
                    if key >= 0 and self.goal[o, key] and not down[key]:
                        fingers.append(f)
                        steps.append(o - src)
                if fingers:
                    out.append(self._set_back(o, np.array(fingers), np.array(steps)))
        return out

    def _set_back(self, o: int, fingers: np.ndarray, steps: np.ndarray):
        def fn():
            self.back[o, fingers] = steps

        return fn

    def _silence_wrong(self, k: int, culprits: set[int], bouncers: set[int]) -> list:
        """Corrections, from step k, of the fingers that sounded a wrong key (``culprits``)
        and start no press: lifting them (a held key is let go: its onset has been scored
        already). Where the wrong onset was a held key bouncing under its own finger
        (``bouncers``), lifting ends the note: pressing that finger deeper keeps the key down
        instead, offered first so that it wins a tie (``retarget.lookahead_hold_down``)."""
        span = slice(k, min(k + LOOKAHEAD_STEPS - 1, len(self.led)))
        out = []
        deepen = np.array(sorted(bouncers), dtype=np.int64)
        if self.hold_down and len(deepen):

            def hold_down():
                self.mod_z[span, deepen] -= _LOOK_DEEPER_M

            out.append(hold_down)
        lift = np.array(sorted(culprits), dtype=np.int64)
        if len(lift):

            def lift_off():
                self.mod_z[span, lift] += _LOOK_LIFT_M

            out.append(lift_off)
        return out

    def _release_holds(self, k: int, o: int, fingers: np.ndarray) -> list:
        """Letting go, from step k to the end of their holds, of the keys the hands of
        ``fingers`` (pressing from step o) hold through o: a hand holding a note may not reach
        its next one. Scored like any correction, so a hold is cut only where the rollout shows
        that it costs an onset or sounds a wrong one."""
        if not self.release:
            return []
        from pandora_data.robot.plan import press_end

        hands = {int(f) // _FINGERS_PER_HAND for f in fingers}
        ends = {}
        for f in range(schema.NUM_FINGERS):
            key = self.led[o, f]
            if (f // _FINGERS_PER_HAND not in hands or f in fingers or key < 0
                    or self.led[k, f] != key or self.onsets[k + 1:o + 1, f].any()):
                continue
            ends[f] = press_end(self.led, o, f)
        if not ends:
            return []

        def release():
            for f, end in ends.items():
                self.mod_z[k:end, f] += _LOOK_LIFT_M

        return [release]


def _same_state(a: dict, b: dict) -> bool:
    """Whether two controller states (dicts of arrays or None) are identical."""
    for key, va in a.items():
        vb = b[key]
        if (va is None) != (vb is None) or (va is not None and not np.array_equal(va, vb)):
            return False
    return True
