"""Command planning for the forearm slides' position servos (RoboPianist's forearm_tx/ty).

A forearm slide is a position actuator of gain ``kp`` on a critically damped joint carrying the
whole hand: ``tau2 x'' + tau1 x' + x = u`` with ``tau1`` ~0.22 s and ``tau2`` ~0.011 s^2
(:func:`pandora_data.robot.action.actuator_lags`). It settles in ~0.4 s, so a left hand leaping an
octave between a bass note and a chord 0.25 s later cannot follow a command that is merely the
path it should take, nor that path plus a feed-forward lead (the lead of a jump is far outside
the ctrlrange and gets clipped). Instead :func:`plan_commands` solves for the command sequence
itself: with the command held over each control step (zero-order hold, as RoboPianist applies
an action), the position at the end of every step is linear in the commands, so

    min_u  sum_t w_t (x_t - x*_t)^2 + wv_t (dt v_t)^2 + reg (u_t - x*_t)^2 + smooth (u_t - u_t-1)^2
    s.t.   lo <= u_t <= hi

is a box-bounded linear least-squares problem. Heavy position weights where the hand plays, a
light one where it is free, and a velocity weight where it plays (a hand sliding through its
onset strikes neighbouring keys) let the optimiser start a leap as soon as the hand is free and
brake it on arrival, using the whole ctrlrange as a lever. The impulse response decays within
``_HORIZON_S``, so the problem is banded and its cost grows linearly with the song.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

_HORIZON_S = 2.0  # impulse response kept this long: a critically damped servo of 0.1 s is ~1e-8 by then
_REG = 1e-4  # weight of (u - x*)^2: keeps free-time commands from wandering
_SMOOTH = 1e-4  # weight of (u_t - u_{t-1})^2
# Each iteration is one banded solve (~4 ms for a minute of music). A chorale whose forearm_ty
# sits on its bounds for half the song (bwv269: 508 of 1161 steps) settles in ~70 iterations;
# at 30 it fell back to lsq_linear, 4.5 s a slide against 0.4 s.
_ACTIVE_SET_ITERS = 200
_BOUND_TOL = 1e-9  # m
_SERVO_FREE_W = 0.01  # forearm position weight while the hand is free (1 while it plays)
_SERVO_VEL_W = 1.0  # weight of (dt * forearm velocity)^2 while the hand presses


@dataclass(frozen=True)
class ServoModel:
    """``tau2 x'' + tau1 x' + x = u``, with u held over each control step.

    Attributes:
        tau1: first-order lag (s).
        tau2: second-order lag (s^2).
        dt: control step (s).
    """

    tau1: float
    tau2: float
    dt: float

    def discrete(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretisation: ``s_{k+1} = A s_k + B u_k``, ``s = (x, v)``."""
        from scipy.linalg import expm

        a = np.array([[0.0, 1.0], [-1.0 / self.tau2, -self.tau1 / self.tau2]])
        b = np.array([0.0, 1.0 / self.tau2])
        m = np.zeros((3, 3))
        m[:2, :2] = a
        m[:2, 2] = b
        e = expm(m * self.dt)
        return e[:2, :2], e[:2, 2]

    def simulate(self, u: np.ndarray, x0: float = 0.0, v0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities at the end of each step under commands ``u`` (T,)."""
        a, b = self.discrete()
        s = np.array([x0, v0], dtype=np.float64)
        xs = np.empty(len(u))
        vs = np.empty(len(u))
        for k, uk in enumerate(u):
            s = a @ s + b * uk
            xs[k], vs[k] = s
        return xs, vs


@functools.lru_cache(maxsize=64)
def _response(model: ServoModel, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Impulse responses of x and v to one step's command (n,), and to the initial state (n, 2).

    Cached: the expert's forearm MPC asks for the same few models every control step.
    """
    a, b = model.discrete()
    gx, gv = np.empty(n), np.empty(n)
    fx, fv = np.empty((n, 2)), np.empty((n, 2))
    s = b.copy()
    p = a.copy()
    for k in range(n):
        gx[k], gv[k] = s
        fx[k], fv[k] = p[0], p[1]
        s = a @ s
        p = a @ p
    for arr in (gx, gv, fx, fv):
        arr.setflags(write=False)  # cached: shared by every caller
    return gx, gv, fx, fv


def plan_commands(model: ServoModel, target: np.ndarray, weight: np.ndarray,
                  vel_weight: np.ndarray, lo: float, hi: float, x0: float = 0.0,
                  v0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Commands for one slide that best track ``target`` where ``weight`` says it matters.

    Args:
        model: the slide's servo.
        target: (T,) wanted position at the end of each step (m).
        weight: (T,) weight of the position error of each step.
        vel_weight: (T,) weight of ``(dt * velocity)^2`` of each step.
        lo, hi: the actuator's ctrlrange (m).
        x0, v0: state before the first step (m, m/s).

    Returns:
        (commands (T,), positions the model predicts at the end of each step (T,)).
    """
    from scipy import sparse
    from scipy.optimize import lsq_linear

    t_len = len(target)
    if t_len == 0:
        return np.zeros(0), np.zeros(0)
    band = min(t_len, max(2, int(np.ceil(_HORIZON_S / model.dt))))
    gx, gv, fx, fv = _response(model, band)
    free_x = fx[:, 0] * x0 + fx[:, 1] * v0
    free_v = fv[:, 0] * x0 + fv[:, 1] * v0
    pad = np.zeros(max(t_len - band, 0))
    free_x = np.concatenate([free_x, pad])[:t_len]
    free_v = np.concatenate([free_v, pad])[:t_len]
    # x_t = free_x_t + sum_{j<=t} gx[t-j] u_j: a lower-banded Toeplitz matrix.
    gx_mat = sparse.diags([np.full(t_len - d, gx[d]) for d in range(band)],
                          [-d for d in range(band)], shape=(t_len, t_len), format="csr")
    gv_mat = sparse.diags([np.full(t_len - d, gv[d]) for d in range(band)],
                          [-d for d in range(band)], shape=(t_len, t_len), format="csr")
    sw = np.sqrt(np.asarray(weight, dtype=np.float64))
    swv = np.sqrt(np.asarray(vel_weight, dtype=np.float64)) * model.dt
    eye = sparse.identity(t_len, format="csr")
    diff = sparse.diags([np.ones(t_len - 1), -np.ones(t_len - 1)], [0, 1],
                        shape=(t_len - 1, t_len), format="csr") if t_len > 1 else \
        sparse.csr_matrix((0, t_len))
    rows = sparse.vstack([sparse.diags(sw) @ gx_mat, sparse.diags(swv) @ gv_mat,
                          np.sqrt(_REG) * eye, np.sqrt(_SMOOTH) * diff], format="csr")
    tgt = np.asarray(target, dtype=np.float64)
    rhs = np.concatenate([sw * (tgt - free_x), -swv * free_v, np.sqrt(_REG) * tgt,
                          np.zeros(diff.shape[0])])
    u = _box_lsq(rows, rhs, lo, hi)
    if u is None:  # the active set did not settle: the general (slower) solver
        u = lsq_linear(rows, rhs, bounds=(lo, hi), method="trf", lsmr_tol="auto", tol=1e-10,
                       max_iter=200).x
    u = np.clip(u, lo, hi)
    return u, free_x + gx_mat @ u


def _box_lsq(a, b: np.ndarray, lo: float, hi: float) -> np.ndarray | None:
    """``min |a u - b|^2, lo <= u <= hi`` by an active set on the banded normal equations.

    The bounds bind on few steps (leaps that need the whole ctrlrange), so a handful of sparse
    solves settle it, ~20x faster than ``lsq_linear``: every step that leaves its bounds is
    bound and every bound one whose gradient points back inside is freed, all at once. That
    can cycle (a set of bounds met again); from then on a pass only binds the steps that leave
    their bounds, or, where none does, frees the one bound step that lowers the cost most.
    Returns None if it did not settle.
    """
    from scipy.sparse.linalg import spsolve

    m = (a.T @ a).tocsc()
    r = a.T @ b
    n = len(r)
    at_lo = np.zeros(n, dtype=bool)
    at_hi = np.zeros(n, dtype=bool)
    seen: set[bytes] = set()
    one_at_a_time = False
    for _ in range(_ACTIVE_SET_ITERS):
        u = np.where(at_lo, lo, np.where(at_hi, hi, 0.0))
        free = ~(at_lo | at_hi)
        if free.any():
            rhs = r[free] - m[free][:, ~free] @ u[~free] if (~free).any() else r[free]
            u[free] = spsolve(m[free][:, free].tocsc(), rhs)
        grad = m @ u - r  # of the half squared residual
        over_lo = free & (u < lo - _BOUND_TOL)
        over_hi = free & (u > hi + _BOUND_TOL)
        # A bound variable whose gradient points back inside would lower the cost if freed.
        release = (at_lo & (grad < 0)) | (at_hi & (grad > 0))
        if not (over_lo.any() or over_hi.any() or release.any()):
            return u
        state = at_lo.tobytes() + at_hi.tobytes()
        one_at_a_time |= state in seen
        seen.add(state)
        if one_at_a_time:
            if over_lo.any() or over_hi.any():
                release[:] = False
            else:
                worst = int(np.argmax(np.where(release, np.abs(grad), -1.0)))
                release[:] = False
                release[worst] = True
        at_lo = (at_lo | over_lo) & ~release
        at_hi = (at_hi | over_hi) & ~release
    return None


def forearm_servos(scene, dt: float) -> list[list[ServoModel]]:
    """Per hand, the servo models of forearm_tx and forearm_ty.

    The other joints are held stiff by their own servos, so a slide moves the whole hand: its
    inertia is the diagonal of the joint-space mass matrix (subtree mass plus armature), not
    the effective inertia with the other joints free that
    :func:`pandora_data.robot.action.actuator_lags` uses for the fingers (that one is 15 %
    light for the forearm, and a step response in RoboPianist's physics matches this one to
    0.3 mm rms).
    """
    import mujoco

    model = scene.model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    out = []
    for h in range(2):
        row = []
        for adr in (scene.tx_qpos[h], scene.joint_qpos(scene.joint_names[h][-1])):
            act = int(np.nonzero((model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT)
                                 & (model.actuator_trnid[:, 0] == model.dof_jntid[adr]))[0][0])
            kp = float(model.actuator_gainprm[act, 0])
            row.append(ServoModel(float(model.dof_damping[adr]) / kp, float(mass[adr, adr]) / kp, dt))
        out.append(row)
    return out


def mpc_command(model: ServoModel, target: np.ndarray, weight: np.ndarray,
                vel_weight: np.ndarray, lo: float, hi: float, x0: float, v0: float) -> float:
    """First command of a short receding-horizon version of :func:`plan_commands`.

    Solved from the measured state, so whatever pushed the slide off its plan (fingers dragging
    on keys, the other joints' reaction) is corrected at the next step. Unconstrained least
    squares, then clipped: over a short horizon the bounds rarely bind and this is ~50x faster
    than the bounded solver.

    Args:
        target, weight, vel_weight: (H,) the plan's terms over the next H steps.
        x0, v0: measured position (m) and velocity (m/s) of the slide.

    Returns:
        the command for the coming step.
    """
    c0, gain = mpc_law(model, target, weight, vel_weight)
    return float(np.clip(c0 + gain[0] * x0 + gain[1] * v0, lo, hi))


def mpc_law(model: ServoModel, target: np.ndarray, weight: np.ndarray,
            vel_weight: np.ndarray) -> tuple[float, np.ndarray]:
    """:func:`mpc_command`'s first command as an affine law of the measured state.

    The least-squares solution is linear in the right-hand side, which is affine in (x0, v0):
    ``u0 = c0 + gain @ (x0, v0)`` (before clipping). The law depends on the plan's terms only, so
    a controller that meets the same step again (the expert's lookahead rollouts, the next pass)
    evaluates it with one dot product.

    Returns:
        (c0 (m), gain (2,): per m of position and per m/s of velocity).
    """
    h = len(target)
    g_x, g_v, fx, fv, diff = _mpc_matrices(model, h)
    sw = np.sqrt(weight)
    swv = np.sqrt(vel_weight) * model.dt
    a = np.vstack([sw[:, None] * g_x, swv[:, None] * g_v, np.sqrt(_REG) * np.eye(h),
                   np.sqrt(_SMOOTH) * diff])
    row = np.linalg.pinv(a)[0]
    p_x, p_v, p_r = row[:h], row[h:2 * h], row[2 * h:3 * h]
    c0 = float(p_x @ (sw * target) + np.sqrt(_REG) * (p_r @ target))
    gain = -(p_x * sw) @ fx - (p_v * swv) @ fv
    return c0, gain


@functools.lru_cache(maxsize=64)
def _mpc_matrices(model: ServoModel, h: int) -> tuple[np.ndarray, ...]:
    """Lower-triangular response matrices of x and v over h steps, free responses, differences."""
    gx, gv, fx, fv = _response(model, h)
    idx = np.subtract.outer(np.arange(h), np.arange(h))
    low = idx >= 0
    g_x = np.where(low, gx[np.clip(idx, 0, None)], 0.0)
    g_v = np.where(low, gv[np.clip(idx, 0, None)], 0.0)
    diff = np.eye(h, k=0)[:-1] - np.eye(h, k=1)[:-1]
    for arr in (g_x, g_v, diff):
        arr.setflags(write=False)
    return g_x, g_v, fx, fv, diff


def servo_forearm(q_ik: np.ndarray, led: np.ndarray, guided: np.ndarray | None,
                  tx_ty_qpos: list[np.ndarray], servos, lo: np.ndarray, hi: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forearm commands planned against the servos' dynamics (:func:`plan_commands`).

    Where a hand presses, holds or approaches a key (``guided`` steps), its forearm must be where
    the IK put it and at rest; while the hand is free, it should already be heading for its next
    press, weakly. The commands are solved for directly, so a leap starts as soon as the hand is
    free, with whatever overshoot in the command the ctrlrange allows.

    Args:
        q_ik: (T, nq) IK solution.
        led: (T, 10) key each finger is commanded to press (-1 none).
        guided: (T, 10) bool, approach and lift steps
            (:func:`pandora_data.robot.plan.approach_and_lift`), or None.
        tx_ty_qpos: per hand, the qpos addresses of forearm_tx and forearm_ty.
        servos: per hand, the (tx, ty) :class:`~pandora_data.robot.servo.ServoModel`.
        lo, hi: (2, 2) ctrlranges of those actuators.

    Returns:
        ((T, nq) NaN except the predicted forearm positions, to hold in the IK;
         (T, 4) commands in RoboPianist's forearm action order (right tx, ty, left tx, ty);
         (3, T, 4) the plan's target, position weight and velocity weight per step and action,
         which the expert's forearm MPC re-solves over its horizon).
    """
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
