"""A raw-MuJoCo view of RoboPianist's environment, for reading its state and for rollouts.

The corrected expert reads the same few quantities after every step (actuator lengths and
velocities, fingertip sites, key activations, finger-key contacts) and, to choose between
corrections, plays a few steps ahead on a copy of the physics. :class:`MjView` does both on a
``mujoco.MjData``: the environment's own (reading) or a private copy (rollouts, stepped exactly as
dm_control's composer does: the hands' actuators set from the action, then ``mj_step2`` +
``mj_step1`` per physics substep). Key activation is RoboPianist's rule
(``robopianist/models/piano/piano.py``): a key is on when its joint, clipped to its range, is
within ``_KEY_THRESHOLD`` of the bottom. Sustain is not simulated in rollouts (it sounds nothing
that the onset metric scores).
"""

from __future__ import annotations

import mujoco
import numpy as np

from pandora_data.schema import HAND_ACTIONS

HAND_ACTUATORS = 2 * HAND_ACTIONS  # both hands' actuators; the 45th action is the sustain pedal
# Everything a step reads back: with it a copy resumes bit for bit (the warm start included).
_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class MjView:
    """Reads (and, on a copy, steps) RoboPianist's physics through raw MuJoCo.

    Args:
        env: a ``PianoWithShadowHands`` composer environment (see :mod:`.env`).
        copy: work on a private copy of the environment's MjData (for rollouts), refreshed with
            :meth:`load`; otherwise read the environment's own data.
    """

    def __init__(self, env, copy: bool = False):
        from robopianist.models.piano import piano as piano_mod

        ph, task = env.physics, env.task
        self.model = ph.model.ptr
        self._src = ph.data.ptr
        self.data = mujoco.MjData(self.model) if copy else self._src
        bind = ph.bind
        self.act_ids = np.concatenate([bind(task.right_hand.actuators).element_id,
                                       bind(task.left_hand.actuators).element_id])
        self.site_ids = np.concatenate([bind(task.right_hand.fingertip_sites).element_id,
                                        bind(task.left_hand.fingertip_sites).element_id])
        self.key_qpos = np.asarray(bind(task.piano.joints).qposadr)
        self.key_range = np.asarray(bind(task.piano.joints).range)
        self.key_threshold = float(piano_mod._KEY_THRESHOLD)
        self.substeps = int(round(task.control_timestep / task.physics_timestep))

    def load(self) -> None:
        """Copies the environment's current state into this view's data (copies only)."""
        mujoco.mj_copyData(self.data, self.model, self._src)

    def state(self) -> np.ndarray:
        """This view's full integration state (MuJoCo's ``mjSTATE_INTEGRATION``: time, qpos,
        qvel, act, the solver's warm start, controls, ...), a flat array."""
        out = np.empty(mujoco.mj_stateSize(self.model, _STATE))
        mujoco.mj_getState(self.model, self.data, out, _STATE)
        return out

    def restore(self, state: np.ndarray) -> None:
        """Sets this view's data (copies only) to a :meth:`state`; it then steps exactly as the
        data the state was taken from. ``mj_step1`` recomputes what :meth:`step` leaves computed
        (positions, contacts, actuator lengths) from the state."""
        mujoco.mj_setState(self.model, self.data, state, _STATE)
        mujoco.mj_step1(self.model, self.data)

    def step(self, action: np.ndarray) -> None:
        """One control step of ``action`` (45,) on this view's data (copies only)."""
        self.data.ctrl[self.act_ids] = action[:HAND_ACTUATORS]
        for _ in range(self.substeps):
            mujoco.mj_step2(self.model, self.data)
            mujoco.mj_step1(self.model, self.data)

    def lengths(self) -> np.ndarray:
        """(44,) hand actuator lengths, in RoboPianist's action order."""
        return self.data.actuator_length[self.act_ids].copy()

    def velocities(self) -> np.ndarray:
        """(44,) hand actuator velocities."""
        return self.data.actuator_velocity[self.act_ids].copy()

    def tips(self) -> np.ndarray:
        """(10, 3) fingertip site positions (right thumb..little, then left), m."""
        return self.data.site_xpos[self.site_ids].copy()

    def activation(self) -> np.ndarray:
        """(88,) bool key activations, RoboPianist's rule."""
        q = np.clip(self.data.qpos[self.key_qpos], self.key_range[:, 0], self.key_range[:, 1])
        return np.abs(q - self.key_range[:, 1]) <= self.key_threshold

    def contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """(geom1, geom2) of the active contacts."""
        n = self.data.ncon
        con = self.data.contact
        return np.asarray(con.geom1[:n]), np.asarray(con.geom2[:n])
