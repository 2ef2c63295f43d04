"""Hands-only MuJoCo model of RoboPianist's two Shadow Hands, for inverse kinematics.

The hands are robopianist's own :class:`~robopianist.models.hands.shadow_hand.ShadowHand` entities
(its shipped MJCF and meshes, nothing copied), placed exactly as
:class:`~robopianist.suite.tasks.base.PianoTask` places them in ``PianoWithShadowHands``: the same
root position and quaternion, attachment yaw, forearm DOFs and forearm-translation range (the piano's
half length, offset by the hand's y). The piano body sits at the world origin with identity
orientation in that task, so this model's world frame *is* the piano frame.

The piano itself is left out: its 88 key joints would only add free DOFs to the IK problem.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

RIGHT, LEFT = 0, 1
HAND_PREFIXES = ("rh_", "lh_")  # robopianist's per-side prefixes, order right then left.
FINGERTIP_BODIES = ("thdistal", "ffdistal", "mfdistal", "rfdistal", "lfdistal")
# Joint pairs driven together by one tendon actuator (A_xxJ0 pulls J1 + J2).
COUPLED_JOINTS = (("FFJ1", "FFJ2"), ("MFJ1", "MFJ2"), ("RFJ1", "RFJ2"), ("LFJ1", "LFJ2"))
FOREARM_TX = "forearm_tx"  # slide along the keyboard (piano-frame y)
FOREARM_TY = "forearm_ty"  # slide toward / away from the player (piano-frame x)


@dataclass(frozen=True)
class HandsScene:
    """The compiled hands-only model and the names that index it.

    Attributes:
        model: MuJoCo model (world frame = piano frame, m).
        fingertip_sites: 10 site names, RoboPianist finger order (right thumb..little, left ...).
        joint_names: per hand, robopianist's ``joints_pos`` order (26 names, prefixed).
        actuator_names: per hand, robopianist's action order (22 names, prefixed).
        qpos_of_state: (52,) model qpos address of each ``observation.state`` entry.
        tx_qpos: (2,) qpos address of forearm_tx for right, left.
        tx_axis_y: (2,) world-y component of each forearm_tx slide axis (+1 or -1).
        root_y: (2,) world y of each forearm at q = 0 (m).
    """

    model: mujoco.MjModel
    fingertip_sites: tuple[str, ...]
    joint_names: tuple[tuple[str, ...], tuple[str, ...]]
    actuator_names: tuple[tuple[str, ...], tuple[str, ...]]
    qpos_of_state: np.ndarray
    tx_qpos: np.ndarray
    tx_axis_y: np.ndarray
    root_y: np.ndarray

    def site_id(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)

    def joint_qpos(self, name: str) -> int:
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise KeyError(f"hands model has no joint {name!r}")
        return int(self.model.jnt_qposadr[jid])


def build_hand_entities():
    """Builds robopianist's right and left ShadowHand entities, configured as PianoTask does.

    Returns:
        (right, left) ShadowHand entities, not yet attached to any arena.
    """
    from robopianist.models.hands import HandSide, shadow_hand
    from robopianist.models.piano import piano as piano_module
    from robopianist.suite.tasks import base as task_base

    piano_half_length = piano_module.Piano().size[1]
    hands = []
    for side, pos, quat in (
        (HandSide.RIGHT, task_base._RIGHT_HAND_POSITION, task_base._RIGHT_HAND_QUATERNION),
        (HandSide.LEFT, task_base._LEFT_HAND_POSITION, task_base._LEFT_HAND_QUATERNION),
    ):
        # Mirrors PianoTask._add_hand (robopianist/suite/tasks/base.py) line for line.
        joint_range = [-piano_half_length - pos[1], piano_half_length - pos[1]]
        hand = shadow_hand.ShadowHand(
            side=side,
            primitive_fingertip_collisions=False,
            restrict_wrist_yaw_range=False,
            reduced_action_space=False,
            forearm_dofs=shadow_hand._DEFAULT_FOREARM_DOFS,
        )
        hand.root_body.pos = pos
        sign = -1 if side == HandSide.LEFT else 1
        rotate_by = np.zeros(4)
        mujoco.mju_axisAngle2Quat(rotate_by, np.array([0.0, 0.0, 1.0]),
                                  np.radians(sign * task_base._ATTACHMENT_YAW))
        final_quat = np.zeros(4)
        mujoco.mju_mulQuat(final_quat, rotate_by, np.asarray(quat, dtype=np.float64))
        hand.root_body.quat = final_quat
        hand.mjcf_model.find("joint", FOREARM_TX).range = joint_range
        hand.mjcf_model.find("actuator", FOREARM_TX).ctrlrange = joint_range
        hands.append(hand)
    return hands[0], hands[1]


@functools.cache
def hands_scene() -> HandsScene:
    """The hands-only scene (built once per process, ~0.3 s)."""
    from dm_control import mjcf

    right, left = build_hand_entities()
    root = mjcf.RootElement(model="pandora_hands")
    for hand in (right, left):
        root.attach(hand.mjcf_model)
    model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    sites, joints, actuators = [], [], []
    for hand in (right, left):
        sites += [s.full_identifier for s in hand.fingertip_sites]
        joints.append(tuple(j.full_identifier for j in hand.joints))
        actuators.append(tuple(a.full_identifier for a in hand.actuators))
    scene_partial = HandsScene(model, tuple(sites), (joints[0], joints[1]),
                               (actuators[0], actuators[1]), np.zeros(0), np.zeros(0),
                               np.zeros(0), np.zeros(0))
    qpos_of_state = np.array([scene_partial.joint_qpos(n) for n in joints[0] + joints[1]])
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    tx_qpos, tx_axis, root_y = [], [], []
    for hand, names in zip((right, left), joints, strict=True):
        tx_name = next(n for n in names if n.endswith(FOREARM_TX))
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, tx_name)
        tx_qpos.append(int(model.jnt_qposadr[jid]))
        tx_axis.append(float(np.round(data.xaxis[jid][1])))
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, hand.root_body.full_identifier)
        root_y.append(float(data.xpos[bid][1]))
    return HandsScene(
        model=model,
        fingertip_sites=tuple(sites),
        joint_names=(joints[0], joints[1]),
        actuator_names=(actuators[0], actuators[1]),
        qpos_of_state=qpos_of_state,
        tx_qpos=np.array(tx_qpos),
        tx_axis_y=np.array(tx_axis),
        root_y=np.array(root_y),
    )
