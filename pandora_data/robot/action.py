"""Hands-model joint positions -> RoboPianist's 45-dim action.

RoboPianist's action (``PianoWithShadowHands.action_spec``) is, in order: the right hand's 22
position-actuator targets (20 hand actuators, of which the four A_xxJ0 drive a fixed tendon
J1 + J2, then forearm_tx and forearm_ty), the left hand's 22, then the sustain pedal in [0, 1].

A position actuator's target is its transmission length: the joint angle for a joint transmission,
``sum(coef * q)`` for a fixed tendon. Both are linear in qpos, so the map is one (44, nq) matrix,
read from MuJoCo's own transmission (``actuator_length``) once, and clipped to each ctrlrange.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pandora_data.robot.scene import HandsScene, hands_scene
from pandora_data.schema import ACTION_DIM, HAND_ACTIONS

SUSTAIN_INDEX = ACTION_DIM - 1
# forearm_tx, forearm_ty: the last two of each hand's actions (right hand, then left).
FOREARM_ACTIONS = np.array([HAND_ACTIONS - 2, HAND_ACTIONS - 1,
                            2 * HAND_ACTIONS - 2, 2 * HAND_ACTIONS - 1])


_MAPS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _action_map(scene: HandsScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(44, nq) matrix, and ctrl low/high (44,), in RoboPianist's hand-action order."""
    key = id(scene.model)
    if key not in _MAPS:
        _MAPS[key] = _build_action_map(scene)
    return _MAPS[key]


def _build_action_map(scene: HandsScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    model = scene.model
    names = scene.actuator_names[0] + scene.actuator_names[1]
    ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names])
    if (ids < 0).any():
        raise RuntimeError("hands model lacks some of robopianist's actuators")
    data = mujoco.MjData(model)
    # Linear transmissions: probe each qpos coordinate with a unit displacement.
    mat = np.zeros((len(ids), model.nq))
    for i in range(model.nq):
        data.qpos[:] = 0.0
        data.qpos[i] = 1.0
        mujoco.mj_fwdPosition(model, data)
        mat[:, i] = data.actuator_length[ids]
    data.qpos[:] = 0.0
    mujoco.mj_fwdPosition(model, data)
    mat -= data.actuator_length[ids][:, None]
    lo, hi = model.actuator_ctrlrange[ids].T
    return mat, lo.copy(), hi.copy()


def qpos_to_action(qpos: np.ndarray, sustain: np.ndarray | float = 0.0,
                   scene: HandsScene | None = None) -> np.ndarray:
    """Maps hands-model joint positions to RoboPianist actions.

    Args:
        qpos: (nq,) or (T, nq) hands-model qpos (model order, see :mod:`.scene`).
        sustain: sustain pedal command in [0, 1], scalar or (T,).
        scene: the hands scene (default: the cached one).

    Returns:
        (45,) or (T, 45) float32 actions, each inside the actuator's ctrlrange.
    """
    scene = scene or hands_scene()
    mat, lo, hi = _action_map(scene)
    q = np.atleast_2d(np.asarray(qpos, dtype=np.float64))
    out = np.empty((len(q), ACTION_DIM), dtype=np.float32)
    out[:, :SUSTAIN_INDEX] = np.clip(q @ mat.T, lo, hi)
    out[:, SUSTAIN_INDEX] = np.clip(np.broadcast_to(sustain, (len(q),)), 0.0, 1.0)
    return out[0] if np.ndim(qpos) == 1 else out


def action_names(scene: HandsScene | None = None) -> list[str]:
    """The 45 action names, as robopianist's action_spec joins them (``<model><actuator>``)."""
    scene = scene or hands_scene()
    out = []
    for model_name, acts in zip(("rh_shadow_hand", "lh_shadow_hand"), scene.actuator_names,
                                strict=True):
        out += [model_name + a.split("/", 1)[1] for a in acts]
    return out + ["sustain"]


_LAGS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def actuator_lags(scene: HandsScene | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per hand actuator, the first- and second-order lags of its position servo (s, s^2).

    A position actuator of gain kp driving a transmission with moment vector g through joints of
    damping C and inertia M follows ``m_eff L'' + c_eff L' = kp (u - L)``, with
    ``c_eff = 1 / (g^T C^-1 g)`` and ``m_eff = 1 / (g^T M^-1 g)`` (at the rest pose). Returns
    ``(c_eff / kp, m_eff / kp)``, each (44,).
    """
    scene = scene or hands_scene()
    key = id(scene.model)
    if key in _LAGS:
        return _LAGS[key]
    model = scene.model
    mat, _, _ = _action_map(scene)  # d(length)/dq; nq == nv for the hands (hinges, slides)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    names = scene.actuator_names[0] + scene.actuator_names[1]
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names]
    kp = model.actuator_gainprm[ids, 0]
    inv_m = np.linalg.inv(mass)
    inv_c = 1.0 / model.dof_damping
    c_eff = 1.0 / np.einsum("ai,i,ai->a", mat, inv_c, mat)
    m_eff = 1.0 / np.einsum("ai,ij,aj->a", mat, inv_m, mat)
    _LAGS[key] = (c_eff / kp, m_eff / kp)
    return _LAGS[key]


def lead_compensate(actions: np.ndarray, dt: float, scene: HandsScene | None = None,
                    gain: float = 1.0) -> np.ndarray:
    """Feed-forward for the servos' lag: ``u = L + gain (tau1 L' + tau2 L'')``.

    Args:
        actions: (T, 45) desired actuator lengths per step (e.g. from :func:`qpos_to_action`).
        dt: control timestep (s).
        gain: scale of the correction (1 = the model's full lag).

    Returns:
        (T, 45) float32 commands, clipped to the ctrlranges (sustain untouched).
    """
    scene = scene or hands_scene()
    _, lo, hi = _action_map(scene)
    tau1, tau2 = actuator_lags(scene)
    a = np.asarray(actions, dtype=np.float64)
    hand = a[:, :SUSTAIN_INDEX]
    if len(a) < 3:
        return np.asarray(actions, dtype=np.float32).copy()
    # Target of step t is reached at the end of the step: differentiate forward in time.
    vel = np.gradient(hand, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    out = a.copy()
    out[:, :SUSTAIN_INDEX] = np.clip(hand + gain * (tau1 * vel + tau2 * acc), lo, hi)
    return out.astype(np.float32)
