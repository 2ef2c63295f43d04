"""Inverse kinematics of the two Shadow Hands onto fingertip targets (mink + daqp).

Two parts:

* :func:`robot_targets` maps human fingertip targets (piano frame, m) to robot fingertip targets:
  each hand is scaled about its wrist proxy, fingers that play a key are put exactly on that key's
  press point at ``press_depth_m`` below its top, and the other fingers are kept ``clearance_m``
  above the keys.
* :class:`HandsIK` (the one to use) solves each control step with a few Gauss-Newton
  iterations, one small box-bounded daqp QP per hand (see its docstring): joint, velocity and
  trust-region bounds as boxes, hovering fingers' phalanges kept above the key tops, the hands
  kept on their own side of a split plane and their forearms ``min_hand_gap_m`` apart. About
  5x the speed of the mink version and more accurate (it rejects steps that raise the cost,
  where mink's fixed-step iteration stalled: that, not the thumb's kinematics, was why the
  thumb stopped ~6-8 mm short of white keys; black-key press points are ~4-7 mm out of the
  thumb's reach because forearm_ty cannot move the hand further from the player than 6 cm).
* :class:`MinkHandsIK` is the earlier mink formulation, kept as the reference the tests check
  the fast solver against: a position-only :class:`mink.FrameTask` per fingertip site (10), a
  posture task, a task tying each tendon-coupled J1 to its J2, joint and velocity limits, and a
  hand-separation limit. Each step warm-starts from the previous step's solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from pandora_data.piano import geometry
from pandora_data.robot.config import DEFAULT_CLEARANCE_M, DEFAULT_PRESS_DEPTH_M, MIN_HAND_GAP_M
from pandora_data.robot.scene import COUPLED_JOINTS, HAND_PREFIXES, HandsScene, hands_scene
from pandora_data.schema import CONTROL_TIMESTEP_S, FINGERS_PER_HAND, NUM_FINGERS

_SOLVER = "daqp"
_DT_S = CONTROL_TIMESTEP_S  # velocity limits act per control step
_DEFAULT_MAX_ITERS = 12
_SETTLE_SOLVES = 4  # extra solves of the first step, from the rest pose
_DEFAULT_TOL_M = 5e-4  # stop iterating once every active fingertip is within 0.5 mm
_STALL_M = 5e-5  # stop iterating when the worst error improves less than this per iteration
_POSTURE_COST = 1e-3
_FOREARM_POSTURE_COST = 0.3
_COUPLING_COST = 1.0
_FRAME_LM_DAMPING = 1e-4
_QP_DAMPING = 1e-6
_HINGE_MAX_VEL = 30.0  # rad/s: a finger can swing ~1.5 rad in one 50 ms step
_SLIDE_MAX_VEL = 4.0  # m/s: forearm jumps of an octave (0.16 m) within one step
_CURLED_JOINTS = ("FFJ3", "FFJ2", "FFJ1", "MFJ3", "MFJ2", "MFJ1", "RFJ3", "RFJ2", "RFJ1", "LFJ3",
                  "LFJ2", "LFJ1")
_REST_CURL = 0.25  # share of each flexion joint's range in the rest pose
_BLACK_KEY_X_BAND = (-0.075, 0.015)  # piano-frame x range covered by black keys (m)


@dataclass(frozen=True)
class IKOptions:
    """Retargeting knobs.

    Attributes:
        press_depth_m: how far below the key top a playing fingertip is aimed (m).
        clearance_m: minimum height of non-playing fingertips above the keys under them (m).
        hand_scale: robot/human hand size ratio; fingertips are scaled about the wrist proxy.
        min_hand_gap_m: minimum y distance from the left to the right forearm (m).
        max_iters: IK iterations per control step at most.
        tol_m: per-fingertip error at which iterating stops (m).
    """

    press_depth_m: float = DEFAULT_PRESS_DEPTH_M
    clearance_m: float = DEFAULT_CLEARANCE_M
    hand_scale: float = 1.0
    min_hand_gap_m: float = MIN_HAND_GAP_M
    max_iters: int = _DEFAULT_MAX_ITERS
    tol_m: float = _DEFAULT_TOL_M


def robot_targets(
    fingertips: np.ndarray,
    key_of_finger: np.ndarray,
    press_depth_m: float | np.ndarray = DEFAULT_PRESS_DEPTH_M,
    clearance_m: float = DEFAULT_CLEARANCE_M,
    hand_scale: float = 1.0,
) -> np.ndarray:
    """Maps human fingertip targets to robot fingertip targets.

    Args:
        fingertips: (T, 10, 3) human fingertips, piano frame (m); NaN where unknown.
        key_of_finger: (T, 10) key index 0..87 each finger plays, -1 if none.
        press_depth_m: depth below the key top for playing fingers (m); scalar or (T, 10).
        clearance_m: non-playing fingertips stay at least this far above the keys (m).
        hand_scale: robot/human size ratio, applied about each hand's wrist proxy (the mean of
            its known fingertips: trajectories carry no wrist, and the centroid moves with it).

    Returns:
        (T, 10, 3) targets (m); NaN rows stay NaN (no target for that finger).
    """
    tips = np.array(fingertips, dtype=np.float64, copy=True)
    keys = np.asarray(key_of_finger)
    t = len(tips)
    if hand_scale != 1.0:
        for h in range(2):
            sl = slice(h * FINGERS_PER_HAND, (h + 1) * FINGERS_PER_HAND)
            with np.errstate(invalid="ignore"):
                centre = np.nanmean(tips[:, sl], axis=1, keepdims=True)
            tips[:, sl] = centre + hand_scale * (tips[:, sl] - centre)
    g = geometry()
    # Non-playing fingers: above the tallest key top they hover over, plus the clearance.
    in_black_band = (tips[..., 0] >= _BLACK_KEY_X_BAND[0]) & (tips[..., 0] <= _BLACK_KEY_X_BAND[1])
    white_top = float(g.top_z[~g.is_black].max())
    black_top = float(g.top_z[g.is_black].max())
    floor = np.where(in_black_band, black_top, white_top) + clearance_m
    with np.errstate(invalid="ignore"):
        tips[..., 2] = np.where(tips[..., 2] < floor, floor, tips[..., 2])
    playing = keys >= 0
    if playing.any():
        depth = np.broadcast_to(np.asarray(press_depth_m, dtype=np.float64), (t, NUM_FINGERS))
        k = keys[playing]
        thumb = (np.nonzero(playing)[1] % FINGERS_PER_HAND == 0).astype(int)
        tips[playing] = g.press_points()[thumb, k]
        tips[playing, 2] = g.top_z[k] - depth[playing]
    return tips


class _CouplingTask(mink.Task):
    """Soft equality q[J1] = q[J2] for each tendon-coupled finger joint pair."""

    def __init__(self, model: mujoco.MjModel, pairs: list[tuple[int, int]], cost: float):
        super().__init__(cost=np.full(len(pairs), cost))
        self._jac = np.zeros((len(pairs), model.nv))
        self._qa = np.array([a for a, _ in pairs])
        self._qb = np.array([b for _, b in pairs])
        for i, (a, b) in enumerate(pairs):
            self._jac[i, model.jnt_dofadr[a]] = 1.0
            self._jac[i, model.jnt_dofadr[b]] = -1.0
        self._qadr_a = model.jnt_qposadr[self._qa]
        self._qadr_b = model.jnt_qposadr[self._qb]

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        q = configuration.q
        return q[self._qadr_a] - q[self._qadr_b]

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        return self._jac


class HandSeparationLimit(mink.Limit):
    """Keeps ``y(right forearm) - y(left forearm) >= min_gap`` (linear in the two forearm_tx).

    The forearm_tx slides are along piano-frame y, so the constraint is exact, not linearised.
    """

    def __init__(self, scene: HandsScene, min_gap_m: float):
        nv = scene.model.nv
        jr, jl = (int(np.nonzero(scene.model.jnt_qposadr == a)[0][0]) for a in scene.tx_qpos)
        self._g = np.zeros((1, nv))
        self._g[0, scene.model.jnt_dofadr[jr]] = -scene.tx_axis_y[0]
        self._g[0, scene.model.jnt_dofadr[jl]] = scene.tx_axis_y[1]
        self._scene = scene
        self._min_gap = min_gap_m

    def gap(self, q: np.ndarray) -> float:
        s = self._scene
        y = s.root_y + s.tx_axis_y * q[s.tx_qpos]
        return float(y[0] - y[1])

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float
                                ) -> mink.limits.Constraint:
        del dt  # positions, not velocities
        # Never ask for more than the current gap can give (keeps the QP feasible).
        slack = max(self.gap(configuration.q) - self._min_gap, 0.0)
        return mink.limits.Constraint(G=self._g, h=np.array([slack]))


@dataclass
class IKResult:
    """IK over a trajectory.

    Attributes:
        qpos: (T, nq) hands-model joint positions (model qpos order).
        achieved: (T, 10, 3) fingertip positions of the IK solution (m).
        error: (T, 10) distance achieved-target (m); NaN where the finger had no target.
        iterations: (T,) IK iterations used per step.
    """

    qpos: np.ndarray
    achieved: np.ndarray
    error: np.ndarray
    iterations: np.ndarray


class MinkHandsIK:
    """Reference IK: one mink QP for both hands (slow; kept to check :class:`HandsIK` against)."""

    def __init__(self, options: IKOptions | None = None, scene: HandsScene | None = None):
        self.options = options or IKOptions()
        self.scene = scene or hands_scene()
        model = self.scene.model
        self.configuration = mink.Configuration(model)
        self.site_ids = np.array([self.scene.site_id(s) for s in self.scene.fingertip_sites])
        self.frame_tasks = [
            mink.FrameTask(s, "site", position_cost=1.0, orientation_cost=0.0,
                           lm_damping=_FRAME_LM_DAMPING)
            for s in self.scene.fingertip_sites
        ]
        self.rest_q = _rest_pose(self.scene.model)
        cost = np.full(model.nv, _POSTURE_COST)
        self._ty_qpos = np.array([self.scene.joint_qpos(n[-1]) for n in self.scene.joint_names])
        cost[self.scene.tx_qpos] = _FOREARM_POSTURE_COST  # nq == nv: hinges and slides only
        cost[self._ty_qpos] = _FOREARM_POSTURE_COST
        self.posture_task = mink.PostureTask(model, cost=cost)
        self.posture_task.set_target(self.rest_q)
        self.configuration.update(self.rest_q)
        rest_tips = self.fingertips()
        # Where each hand's fingertips sit relative to its forearm at rest: places the forearm.
        self._rest_tip_centre = np.stack([rest_tips[h * FINGERS_PER_HAND:(h + 1) * FINGERS_PER_HAND]
                                          .mean(axis=0) for h in range(2)])
        pairs = []
        for prefix in HAND_PREFIXES:
            hand = "rh_shadow_hand/" if prefix == "rh_" else "lh_shadow_hand/"
            for j1, j2 in COUPLED_JOINTS:
                pairs.append(tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT,
                                                     f"{hand}{prefix}{j}") for j in (j1, j2)))
        self.coupling_task = _CouplingTask(model, pairs, _COUPLING_COST)
        velocities = {}
        for j in range(model.njnt):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            slide = model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
            velocities[name] = _SLIDE_MAX_VEL if slide else _HINGE_MAX_VEL
        self.separation = HandSeparationLimit(self.scene, self.options.min_hand_gap_m)
        self.limits = [
            mink.ConfigurationLimit(model),
            mink.VelocityLimit(model, velocities),
            self.separation,
        ]
        self.reset()

    def reset(self, q: np.ndarray | None = None) -> None:
        """Restarts the warm start from ``q`` (default: the rest pose)."""
        self.configuration.update(self.rest_q.copy() if q is None else np.asarray(q, float))

    def fingertips(self) -> np.ndarray:
        """(10, 3) fingertip site positions of the current configuration (m)."""
        return self.configuration.data.site_xpos[self.site_ids].copy()

    def _posture_for(self, targets: np.ndarray) -> np.ndarray:
        return posture_for(targets, self.rest_q, self.configuration.q, self.scene, self._ty_qpos,
                           self._rest_tip_centre)

    def solve(self, targets: np.ndarray, weights: np.ndarray | None = None
              ) -> tuple[np.ndarray, int]:
        """Moves the warm-started configuration toward one step's targets.

        Args:
            targets: (10, 3) fingertip targets (m); NaN rows are ignored (no target).
            weights: optional (10,) relative weight of each fingertip target (default 1).

        Returns:
            (qpos copy, iterations used).
        """
        opts = self.options
        active = ~np.isnan(targets).any(axis=1)
        self.posture_task.set_target(self._posture_for(targets))
        tasks: list[mink.Task] = [self.posture_task, self.coupling_task]
        for i, task in enumerate(self.frame_tasks):
            if active[i]:
                task.set_position_cost(1.0 if weights is None else float(weights[i]))
                task.set_target(mink.SE3.from_translation(targets[i]))
                tasks.append(task)
        dt_iter = _DT_S / opts.max_iters  # the velocity limits then bound the whole step
        iters = 0
        prev = np.inf
        while iters < opts.max_iters:
            iters += 1
            v = mink.solve_ik(self.configuration, tasks, dt_iter, _SOLVER, damping=_QP_DAMPING,
                              limits=self.limits)
            self.configuration.integrate_inplace(v, dt_iter)
            err = np.linalg.norm(self.fingertips()[active] - targets[active], axis=1)
            worst = float(err.max()) if err.size else 0.0
            # Done when within tolerance, or when the posture prior / limits stop progress.
            if worst < opts.tol_m or prev - worst < _STALL_M:
                break
            prev = worst
        return self.configuration.q.copy(), iters

    def solve_trajectory(self, targets: np.ndarray, q0: np.ndarray | None = None,
                         progress=None, weights: np.ndarray | None = None) -> IKResult:
        """Solves every step in order, each warm-started from the previous one.

        Args:
            targets: (T, 10, 3) fingertip targets (m); NaN rows ignored.
            q0: initial configuration (default: rest pose, then the first step solved from it
                with extra iterations so the episode does not start mid-motion).
            progress: optional ``progress(n_done)`` callback.
            weights: optional (T, 10) per-step fingertip weights (see :meth:`solve`).
        """
        return _solve_trajectory(self, targets, q0, progress, weights)


# Fast per-hand solver (HandsIK) ------------------------------------------------------------
_SITE_POS_COST = 1.0
_FAST_POSTURE_COST = 1e-3  # per rad: a 1 rad posture deviation weighs like 1 mm of tip error
_FAST_FOREARM_COST = 0.05  # per m: a weak prior only (1 cm of forearm offset ~ 0.5 mm of tip)
_MAX_HINGE_STEP = 0.35  # rad per Gauss-Newton iteration: keeps each step in the linear regime
_MAX_SLIDE_STEP = 0.04  # m per iteration
_STALL_REL = 0.02
_TRUST_SHRINK = 0.25  # trust-region scale after a step that raised the cost
_MIN_TRUST_SCALE = 0.01  # stop a hand once an iteration lowers its cost by less than 2 %
_CLEAR_JOINT_M = 0.011  # phalanx capsule radius 9 mm + 2 mm: joints stay this far above the tops
_CLEAR_TIP_M = 0.006  # fingertip site (on the pad surface) clearance above the tops
_CLEAR_BODIES = ("middle", "distal")  # bodies whose origins (PIP, DIP joints) must stay clear
_DIGITS = ("th", "ff", "mf", "rf", "lf")
# Inner side of each hand (the thumb and index point toward the other hand): these points stay
# on their hand's side of a split plane y = c, so the hands cannot collide.
_SIDE_BODIES = ("thmiddle", "thdistal", "ffmiddle", "ffdistal")
_SIDE_MARGIN_M = 0.012  # capsule radius 9-10 mm + 2 mm, each side of the split plane
_INF = 1e30


class _Gap:
    """Forearm y separation of a qpos (what :class:`HandSeparationLimit` bounds, for both IKs)."""

    def __init__(self, scene: HandsScene, min_gap_m: float):
        self._scene = scene
        self.min_gap = min_gap_m

    def y(self, q: np.ndarray) -> np.ndarray:
        s = self._scene
        return s.root_y + s.tx_axis_y * q[s.tx_qpos]

    def gap(self, q: np.ndarray) -> float:
        y = self.y(q)
        return float(y[0] - y[1])


class HandsIK:
    """Fast warm-started IK for both hands (one instance per worker; not thread-safe).

    Each control step runs a few Gauss-Newton iterations. One forward-kinematics pass per
    iteration serves both hands; each hand then solves its own 22-variable QP with daqp (the 26
    joints with the four tendon-coupled J1/J2 pairs merged into one variable each, as the
    tendon actuator drives them): minimise ``sum w_i^2 |J_i dz - e_i|^2`` over the hand's active
    fingertips plus a weak posture prior, subject to box bounds that hold the joint limits, the
    per-step velocity limits and a per-iteration trust region, and, for fingers marked ``clear``,
    linearised constraints keeping their PIP and DIP joints and tip above the key tops (so a
    hovering finger cannot strike a key with a phalanx). The hands are coupled only through two
    split points fixed before the step: the minimum forearm gap becomes a bound on each
    forearm's slide, and each hand's thumb and index (middle and distal phalanges, thumb tip)
    stay ``_SIDE_MARGIN_M`` on their side of a plane midway between the hands' innermost targets
    (in RoboPianist the thumbs collide long before the forearms do).
    A hand stops iterating once its fingertips are within ``tol_m`` or its cost stalls.
    """

    def __init__(self, options: IKOptions | None = None, scene: HandsScene | None = None):
        import ctypes

        self.options = options or IKOptions()
        self.scene = scene or hands_scene()
        m = self.scene.model
        if m.nq != m.nv or not np.array_equal(m.jnt_qposadr, m.jnt_dofadr):
            raise RuntimeError("hands model must have hinge/slide joints only (nq == nv)")
        self.model = m
        self.data = mujoco.MjData(m)
        self.site_ids = np.array([self.scene.site_id(s) for s in self.scene.fingertip_sites])
        self.rest_q = _rest_pose(m)
        self.lo = np.empty(m.nq)
        self.hi = np.empty(m.nq)
        self.lo[m.jnt_qposadr], self.hi[m.jnt_qposadr] = m.jnt_range.T
        slide = np.zeros(m.nq, dtype=bool)
        slide[m.jnt_qposadr] = m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE
        self.vstep = np.where(slide, _SLIDE_MAX_VEL, _HINGE_MAX_VEL) * _DT_S
        self.trust = np.where(slide, _MAX_SLIDE_STEP, _MAX_HINGE_STEP)
        self._ty_qpos = np.array([self.scene.joint_qpos(n[-1]) for n in self.scene.joint_names])
        self.separation = _Gap(self.scene, self.options.min_hand_gap_m)
        self._hands = [self._hand_layout(h) for h in range(2)]
        # Jacobian buffers of one hand's step: its fingertips, and its constrained points (per
        # finger its tip and phalanx joints, then the split plane's thumb tip and side bodies).
        self._site_jac = np.zeros((FINGERS_PER_HAND, 3, m.nv))
        self._point_jac = np.zeros((FINGERS_PER_HAND * (1 + len(_CLEAR_BODIES)) + 1
                                    + len(_SIDE_BODIES), 3, m.nv))
        self._split: float | None = None
        self._sense = {}
        self._ctype = ctypes.c_int
        self.q = self.rest_q.copy()
        self._fk(self.q)
        rest_tips = self.fingertips()
        self._rest_tip_centre = np.stack([rest_tips[h * FINGERS_PER_HAND:(h + 1) * FINGERS_PER_HAND]
                                          .mean(axis=0) for h in range(2)])
        g = geometry()
        self._white_top = float(g.top_z[~g.is_black].max())
        self._black_top = float(g.top_z[g.is_black].max())

    def _hand_layout(self, h: int) -> dict:
        """qpos addresses of hand h, its reduced variables (z) and the map dq = S dz."""
        m, s = self.model, self.scene
        names = s.joint_names[h]
        qadr = np.array([s.joint_qpos(n) for n in names])
        prefix = HAND_PREFIXES[h]
        merged = {f"{prefix}{j2}": f"{prefix}{j1}" for j1, j2 in COUPLED_JOINTS}
        var_names = [n for n in names if not n.endswith(tuple(merged))]
        col = {n: i for i, n in enumerate(var_names)}
        sel = np.zeros((len(names), len(var_names)))
        for r, n in enumerate(names):
            leaf = n.rsplit("/", 1)[-1]
            partner = next((v for v in var_names if v.endswith("/" + merged[leaf])), None) \
                if leaf in merged else None
            sel[r, col[partner if partner else n]] = 1.0
        zq = qadr[[names.index(n) for n in var_names]]  # qpos address that carries each z
        cost = np.full(len(var_names), _FAST_POSTURE_COST)
        for i, n in enumerate(var_names):
            if n.endswith((FOREARM_TX_SUFFIX, FOREARM_TY_SUFFIX)):
                cost[i] = _FAST_FOREARM_COST
        hand_model = "rh_shadow_hand/" if h == 0 else "lh_shadow_hand/"
        clear_bodies = []
        for d in _DIGITS:
            ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{hand_model}{prefix}{d}{b}")
                   for b in _CLEAR_BODIES]
            if min(ids) < 0:
                raise RuntimeError(f"hands model lacks the {d} phalanx bodies")
            clear_bodies.append(ids)
        side_bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{hand_model}{prefix}{b}")
                       for b in _SIDE_BODIES]
        # The selection matrix as indices: each qpos row carries one variable, and a
        # variable's Jacobian column is one joint's or the sum of a coupled pair's.
        rows_of = [np.nonzero(sel[:, c])[0] for c in range(len(var_names))]
        if max(len(r) for r in rows_of) > 2:
            raise RuntimeError("a reduced IK variable couples more than two joints")
        pair_var = np.array([c for c, r in enumerate(rows_of) if len(r) == 2], dtype=np.int64)
        w2 = cost ** 2
        return {"qadr": qadr, "side_bodies": side_bodies,
                "var_of_row": np.argmax(sel, axis=1), "q_first": qadr[[r[0] for r in rows_of]],
                "pair_var": pair_var,
                "q_second": np.array([qadr[rows_of[c][1]] for c in pair_var], dtype=np.int64),
                "h0": np.diag(w2), "diag": np.diag_indices(len(var_names)),
                "side_sign": 1.0 if h == 0 else -1.0,
                "zq": zq, "w2": w2, "nz": len(var_names), "clear_bodies": clear_bodies,
                "fingers": np.arange(h * FINGERS_PER_HAND, (h + 1) * FINGERS_PER_HAND)}

    def _fk(self, q: np.ndarray) -> None:
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    def reset(self, q: np.ndarray | None = None) -> None:
        """Restarts the warm start from ``q`` (default: the rest pose)."""
        self.q = (self.rest_q if q is None else np.asarray(q, dtype=np.float64)).copy()
        self._fk(self.q)

    def fingertips(self) -> np.ndarray:
        """(10, 3) fingertip site positions of the current configuration (m)."""
        return self.data.site_xpos[self.site_ids].copy()

    def _posture_for(self, targets: np.ndarray) -> np.ndarray:
        q = posture_for(targets, self.rest_q, self.q, self.scene, self._ty_qpos,
                        self._rest_tip_centre)
        return np.clip(q, self.lo, self.hi)

    def _gap_bounds(self, q_post: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Bounds each forearm slide so that the forearms stay ``min_gap`` apart (in place)."""
        s, gap = self.scene, self.options.min_hand_gap_m
        y_cur = self.separation.y(self.q)
        reach = self.vstep[s.tx_qpos]
        split = float(np.mean(self.separation.y(q_post)))
        low, high = y_cur[1] - reach[1] + gap / 2, y_cur[0] + reach[0] - gap / 2
        split = float(np.clip(split, low, high)) if low <= high else float(np.mean(y_cur))
        for h, bound_y in ((0, split + gap / 2), (1, split - gap / 2)):
            a = s.tx_qpos[h]
            q_bound = (bound_y - s.root_y[h]) / s.tx_axis_y[h]
            # Right hand: y >= bound; left: y <= bound. The axis sign flips the q inequality.
            if (h == 0) == (s.tx_axis_y[h] > 0):
                lo[a] = max(lo[a], q_bound)
            else:
                hi[a] = min(hi[a], q_bound)

    def _split_plane(self, targets: np.ndarray, active: np.ndarray) -> float | None:
        """y of the plane between the hands: midway between their innermost targets.

        A hand without targets yields: the plane sits just past the other hand's innermost
        target, so only the idle hand is pushed out of the way. None without any target.
        """
        inner = []
        for h, hand in enumerate(self._hands):
            f = hand["fingers"]
            ys = targets[f[active[f]], 1]
            inner.append(None if not len(ys) else (ys.min() if h == 0 else ys.max()))
        if inner[0] is None and inner[1] is None:
            return None
        if inner[1] is None:
            return float(inner[0] - 2 * _SIDE_MARGIN_M)
        if inner[0] is None:
            return float(inner[1] + 2 * _SIDE_MARGIN_M)
        return float(np.mean(inner))

    def _hand_qp(self, hand: dict, err: np.ndarray, w: np.ndarray, active: np.ndarray,
                 clear: np.ndarray | None, q_post: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, scale: float = 1.0) -> np.ndarray | None:
        """One Gauss-Newton step of one hand; returns dq for its qpos block, or None.

        Its per-point Python work is most of the IK's time (each point a few small numpy
        calls), so a step's Jacobians are mapped to the hand's reduced variables in one go
        (:meth:`_reduce`).
        """
        import daqp

        m, d = self.model, self.data
        zq, nz = hand["zq"], hand["nz"]
        h_mat = hand["h0"].copy()
        grad = hand["w2"] * (self.q[zq] - q_post[zq])
        fingers = hand["fingers"]
        on = fingers[active[fingers]]
        if len(on):
            jac = self._site_jac[:len(on)]
            for i, f in enumerate(on):
                mujoco.mj_jacSite(m, d, jac[i], None, int(self.site_ids[f]))
            jz_all = self._reduce(hand, jac)
            for i, f in enumerate(on):
                jz = jz_all[i]
                wf = w[f] * w[f]
                h_mat += wf * (jz.T @ jz)
                grad -= wf * (jz.T @ err[f])
        # The inequality rows, in a fixed order: per clear finger its tip and its phalanx
        # joints, then the split plane's thumb tip and side bodies.
        points: list[tuple[bool, int]] = []  # (is a site, its id)
        if clear is not None:
            for local in np.nonzero(clear[fingers])[0]:
                points.append((True, int(self.site_ids[fingers[local]])))
                points += [(False, b) for b in hand["clear_bodies"][local]]
        n_clear = len(points)
        if self._split is not None:
            points.append((True, int(self.site_ids[fingers[0]])))
            points += [(False, b) for b in hand["side_bodies"]]
        n_ineq = len(points)
        a_mat, rhs = np.empty((n_ineq, nz)), np.empty(n_ineq)
        if n_ineq:
            jac = self._point_jac[:n_ineq]
            pos = np.empty((n_ineq, 3))
            for i, (is_site, ident) in enumerate(points):
                if is_site:
                    mujoco.mj_jacSite(m, d, jac[i], None, ident)
                    pos[i] = d.site_xpos[ident]
                else:
                    mujoco.mj_jacBody(m, d, jac[i], None, ident)
                    pos[i] = d.xpos[ident]
            if n_clear:
                # z(point) + Jz dz >= floor  <=>  -Jz dz <= z - floor
                p = pos[:n_clear]
                black = (p[:, 0] >= _BLACK_KEY_X_BAND[0]) & (p[:, 0] <= _BLACK_KEY_X_BAND[1])
                margin = np.where([is_site for is_site, _ in points[:n_clear]],
                                  _CLEAR_TIP_M, _CLEAR_JOINT_M)
                a_mat[:n_clear] = -self._reduce(hand, jac[:n_clear, 2])
                rhs[:n_clear] = (p[:, 2] - np.where(black, self._black_top, self._white_top)
                                 - margin)
            if n_ineq > n_clear:
                # sign * (y + Jy dz - c) >= margin  <=>  -sign Jy dz <= sign (y - c) - margin
                sign = hand["side_sign"]
                a_mat[n_clear:] = -sign * self._reduce(hand, jac[n_clear:, 1])
                rhs[n_clear:] = sign * (pos[n_clear:, 1] - self._split) - _SIDE_MARGIN_M
        h_mat[hand["diag"]] += _QP_DAMPING
        z = self.q[zq]
        step = np.minimum(hi[zq] - z, scale * self.trust[zq])
        back = np.maximum(lo[zq] - z, -scale * self.trust[zq])
        back = np.minimum(back, step)
        upper = np.concatenate([step, rhs])
        lower = np.concatenate([back, np.full(n_ineq, -_INF)])
        sense = self._sense.get(nz + n_ineq)
        if sense is None:
            sense = self._sense[nz + n_ineq] = np.zeros(nz + n_ineq, dtype=self._ctype)
        dz, _, flag, _ = daqp.solve(h_mat, grad, a_mat, upper, lower, sense)
        if flag < 0 and n_ineq:
            # Infeasible within this step's box (a point already below its floor by more than
            # the step can fix): ask only that no violated point gets worse.
            upper[nz:] = np.maximum(upper[nz:], 0.0)
            dz, _, flag, _ = daqp.solve(h_mat, grad, a_mat, upper, lower, sense)
        if flag < 0 and n_ineq:
            dz, _, flag, _ = daqp.solve(h_mat, grad, np.zeros((0, nz)), step, back,
                                        self._sense.setdefault(nz, np.zeros(nz, self._ctype)))
        if flag < 0:
            return None
        return dz[hand["var_of_row"]]

    @staticmethod
    def _reduce(hand: dict, jac: np.ndarray) -> np.ndarray:
        """Jacobians in the hand's reduced variables: (..., nv) full ones to (..., nz).

        A variable is one joint or a coupled pair (its column the sum of the two): the same
        numbers as the product with the hand's selection matrix, with fewer operations.
        """
        # (Indexing the last axis leaves the result strided, and BLAS rounds a strided
        # product differently.)
        out = np.ascontiguousarray(jac[..., hand["q_first"]])
        pairs = hand["pair_var"]
        if len(pairs):
            out[..., pairs] += jac[..., hand["q_second"]]
        return out

    def solve(self, targets: np.ndarray, weights: np.ndarray | None = None,
              clear: np.ndarray | None = None, fixed: np.ndarray | None = None
              ) -> tuple[np.ndarray, int]:
        """Moves the warm-started configuration toward one step's targets.

        Args:
            targets: (10, 3) fingertip targets (m); NaN rows are ignored (no target).
            weights: optional (10,) relative weight of each fingertip target (default 1).
            clear: optional (10,) bool: fingers whose PIP, DIP and tip must stay above the
                key tops (non-playing fingers), as hard linearised constraints.
            fixed: optional (nq,) joint positions to hold (NaN = free), e.g. a forearm path
                planned elsewhere; clipped to what the step's velocity limits allow.

        Returns:
            (qpos copy, iterations used: the larger of the two hands').
        """
        opts = self.options
        active = ~np.isnan(targets).any(axis=1)
        w = np.where(active, _SITE_POS_COST if weights is None else np.asarray(weights), 0.0)
        tg = np.where(active[:, None], targets, 0.0)
        q_post = self._posture_for(targets)
        lo = np.maximum(self.lo, self.q - self.vstep)
        hi = np.minimum(self.hi, self.q + self.vstep)
        self._gap_bounds(q_post, lo, hi)
        lo = np.minimum(lo, hi)
        self._split = self._split_plane(targets, active)
        if fixed is not None:
            pin = ~np.isnan(fixed)
            lo[pin] = hi[pin] = np.clip(fixed[pin], lo[pin], hi[pin])
            q_post[pin] = lo[pin]
            # Start there: a pinned joint far from the warm start would otherwise have to jump
            # past the trust region in one QP, which the clearance rows can make infeasible.
            self.q[pin] = lo[pin]
            self._fk(self.q)
        done = [False, False]
        prev = [np.inf, np.inf]
        scale = [1.0, 1.0]  # trust-region scale per hand, shrunk when a step made things worse
        saved: list[np.ndarray | None] = [None, None]
        retry = [False, False]
        iters = 0
        for it in range(opts.max_iters + 1):
            err = tg - self.data.site_xpos[self.site_ids]
            err[~active] = 0.0
            dist = np.linalg.norm(err, axis=1)
            moved = False
            for h, hand in enumerate(self._hands):
                if done[h]:
                    continue
                f, zq, qadr = hand["fingers"], hand["zq"], hand["qadr"]
                cost = float(np.sum((w[f] * dist[f]) ** 2)
                             + np.sum(hand["w2"] * (self.q[zq] - q_post[zq]) ** 2))
                if retry[h]:
                    retry[h] = False
                elif cost > prev[h]:
                    # The linearisation overshot: undo the step and retry with a smaller one.
                    self.q[qadr] = saved[h]
                    scale[h] *= _TRUST_SHRINK
                    retry[h] = scale[h] >= _MIN_TRUST_SCALE and it < opts.max_iters
                    done[h] = not retry[h]
                    moved = True
                    continue
                elif (it == opts.max_iters or float(dist[f].max()) < opts.tol_m
                      or prev[h] - cost < _STALL_REL * prev[h]):
                    done[h] = True
                    continue
                if it == opts.max_iters:
                    done[h] = True
                    continue
                prev[h] = cost
                dq = self._hand_qp(hand, err, w, active, clear, q_post, lo, hi, scale[h])
                if dq is None:
                    done[h] = True
                    continue
                saved[h] = self.q[qadr].copy()
                self.q[qadr] += dq
                moved = True
            if not moved:
                break
            iters = it + 1
            self._fk(self.q)
        return self.q.copy(), iters

    def solve_trajectory(self, targets: np.ndarray, q0: np.ndarray | None = None,
                         progress=None, weights: np.ndarray | None = None,
                         clear: np.ndarray | None = None,
                         fixed: np.ndarray | None = None) -> IKResult:
        """Solves every step in order, each warm-started from the previous one.

        Args:
            targets: (T, 10, 3) fingertip targets (m); NaN rows ignored.
            q0: initial configuration (default: rest pose, then the first step solved from it
                with extra iterations so the episode does not start mid-motion).
            progress: optional ``progress(n_done)`` callback.
            weights: optional (T, 10) per-step fingertip weights (see :meth:`solve`).
            clear: optional (T, 10) per-step clearance mask (see :meth:`solve`).
            fixed: optional (T, nq) joint positions to hold per step, NaN = free.
        """
        return _solve_trajectory(self, targets, q0, progress, weights, clear, fixed)


def _solve_trajectory(solver, targets: np.ndarray, q0: np.ndarray | None, progress,
                      *per_step: np.ndarray | None) -> IKResult:
    """The step loop both solvers share: warm starts, the settling solve, the per-step record.

    ``per_step`` are the optional (T, ...) arrays passed on, row by row, after the targets to
    ``solver.solve`` (weights, and for :class:`HandsIK` clear and fixed).
    """
    t = len(targets)
    nq = solver.scene.model.nq
    out = IKResult(np.zeros((t, nq)), np.zeros((t, NUM_FINGERS, 3)),
                   np.full((t, NUM_FINGERS), np.nan), np.zeros(t, dtype=np.int64))
    solver.reset(q0)

    def row(k):
        return [None if a is None else a[k] for a in per_step]

    if t and q0 is None:
        for _ in range(_SETTLE_SOLVES):  # settle onto the first targets before timing matters
            solver.solve(targets[0], *row(0))
    for k in range(t):
        q, iters = solver.solve(targets[k], *row(k))
        out.qpos[k] = q
        out.iterations[k] = iters
        out.achieved[k] = solver.fingertips()
        active = ~np.isnan(targets[k]).any(axis=1)
        out.error[k, active] = np.linalg.norm(out.achieved[k, active] - targets[k, active],
                                              axis=1)
        if progress is not None:
            progress(k + 1)
    return out


FOREARM_TX_SUFFIX = "forearm_tx"
FOREARM_TY_SUFFIX = "forearm_ty"


def posture_for(targets: np.ndarray, rest_q: np.ndarray, current_q: np.ndarray, scene: HandsScene,
                ty_qpos: np.ndarray, rest_tip_centre: np.ndarray) -> np.ndarray:
    """Rest pose with each forearm placed under the centre of its hand's targets.

    Fingertip tasks alone leave the forearm slides and the wrist trading off freely (the solution
    drifts along that null space); this prior pins it where a pianist's arm is. A hand with no
    target keeps its current forearm position.

    Args:
        targets: (10, 3) fingertip targets (m), NaN rows for none.
        rest_q: the rest pose (nq,).
        current_q: the current configuration (nq,).
        scene: the hands scene (``tx_qpos``, ``tx_axis_y``).
        ty_qpos: per hand, the qpos index of forearm_ty.
        rest_tip_centre: (2, 3) per hand, the fingertips' centre at the rest pose (m).
    """
    q = rest_q.copy()
    for h in range(2):
        tips = targets[h * FINGERS_PER_HAND:(h + 1) * FINGERS_PER_HAND]
        tips = tips[~np.isnan(tips).any(axis=1)]
        if not len(tips):
            q[scene.tx_qpos[h]] = current_q[scene.tx_qpos[h]]
            q[ty_qpos[h]] = current_q[ty_qpos[h]]
            continue
        centre = tips.mean(axis=0)
        q[scene.tx_qpos[h]] = (centre[1] - rest_tip_centre[h, 1]) * scene.tx_axis_y[h]
        # forearm_ty slides along -x (away from the player) for both hands.
        q[ty_qpos[h]] = rest_tip_centre[h, 0] - centre[0]
    return q


def _rest_pose(model: mujoco.MjModel) -> np.ndarray:
    """A relaxed playing posture: finger flexion joints part-way into their range."""
    q = np.zeros(model.nq)
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        if name.endswith(_CURLED_JOINTS):
            lo, hi = model.jnt_range[j]
            q[model.jnt_qposadr[j]] = lo + _REST_CURL * (hi - lo)
    return q
