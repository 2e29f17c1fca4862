"""The Panda's per-substep control in LIBERO: OSC_POSE on the arm plus robosuite's gripper ramp.

Reads the arm's kinematics and dynamics from forwarded MJX data (what robosuite's
Controller.update reads from C MuJoCo) and produces the full actuator command vector.
Shapes are for one world.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from svla_jax.sim import osc


class RobotIndices(NamedTuple):
    """Model indices of the robot's parts (static: numpy, so they index at trace time)."""

    arm_qpos: np.ndarray  # (7,)
    arm_dof: np.ndarray  # (7,)
    arm_actuators: np.ndarray  # (7,)
    gripper_qpos: np.ndarray  # (2,)
    gripper_actuators: np.ndarray  # (2,)
    gripper_ctrl_mid: np.ndarray  # (2,) centre of each finger actuator's ctrlrange
    gripper_ctrl_half: np.ndarray  # (2,) half width of it
    gripper_speed: float  # per-substep change of the normalized finger command
    eef_site: int
    eef_site_body: int
    eef_body: int  # body whose orientation robosuite reports as eef_quat
    arm_mass_adr: np.ndarray  # (7, 7) index of each arm inertia entry in MuJoCo's sparse M


def _arm_mass_addresses(mj_model, arm_dof: np.ndarray) -> np.ndarray:
    """Where M[i, j] (arm dofs i, j) sits in MuJoCo's sparse lower-triangular M (CSR: M_rowadr,
    M_rownnz, M_colind), which MJX-warp keeps as is."""
    adr = np.zeros((len(arm_dof), len(arm_dof)), np.int64)
    for a, i in enumerate(arm_dof):
        for b, j in enumerate(arm_dof):
            row, col = max(i, j), min(i, j)
            start = mj_model.M_rowadr[row]
            cols = mj_model.M_colind[start:start + mj_model.M_rownnz[row]]
            hits = np.flatnonzero(cols == col)
            adr[a, b] = start + hits[0] if hits.size else -1
    if (adr < 0).any():
        raise ValueError("arm dofs are not one kinematic chain: their inertia block is not in sparse M")
    return adr


def indices_from_meta(meta: dict, mj_model) -> RobotIndices:
    ctrlrange = np.asarray(meta["gripper_ctrlrange"])
    site = int(meta["eef_site_id"])
    return RobotIndices(
        np.asarray(meta["arm_qpos_adr"]), np.asarray(meta["arm_dof_adr"]), np.asarray(meta["arm_actuator_ids"]),
        np.asarray(meta["gripper_qpos_adr"]), np.asarray(meta["gripper_actuator_ids"]),
        ctrlrange.mean(1), (ctrlrange[:, 1] - ctrlrange[:, 0]) / 2.0, float(meta["gripper_speed"]),
        site, int(mj_model.site_bodyid[site]), int(meta["eef_body_id"]),
        _arm_mass_addresses(mj_model, np.asarray(meta["arm_dof_adr"])))


class ArmState(NamedTuple):
    ee_pos: jnp.ndarray  # (3,) grip site position
    ee_mat: jnp.ndarray  # (3, 3) grip site orientation
    ee_vel: jnp.ndarray  # (3,)
    ee_angvel: jnp.ndarray  # (3,)
    jac_pos: jnp.ndarray  # (3, 7)
    jac_ori: jnp.ndarray  # (3, 7)
    mass: jnp.ndarray  # (7, 7)
    bias: jnp.ndarray  # (7,)
    joint_pos: jnp.ndarray  # (7,)
    joint_vel: jnp.ndarray  # (7,)


def arm_state(mx: mjx.Model, d: mjx.Data, idx: RobotIndices) -> ArmState:
    """What robosuite's Controller.update reads, from data forwarded at the current state."""
    ee_pos = d.site_xpos[idx.eef_site]
    jac_pos, jac_ori = mjx.jac(mx, d, ee_pos, idx.eef_site_body)  # (nv, 3) each
    jac_pos, jac_ori = jac_pos[idx.arm_dof].T, jac_ori[idx.arm_dof].T
    qvel = d.qvel[idx.arm_dof]
    # mjx.full_m mis-reads MJX-warp's sparse M in mujoco-mjx 3.17 (returns it flat); index it ourselves.
    m_data = d._impl.M
    mass = m_data[np.ix_(idx.arm_dof, idx.arm_dof)] if m_data.ndim == 2 else m_data[idx.arm_mass_adr]
    return ArmState(ee_pos, d.site_xmat[idx.eef_site], jac_pos @ qvel, jac_ori @ qvel, jac_pos, jac_ori,
                    mass, d.qfrc_bias[idx.arm_dof], d.qpos[idx.arm_qpos], qvel)


def gripper_ramp(finger_action: jnp.ndarray, command: jnp.ndarray, speed: float) -> jnp.ndarray:
    """PandaGripper.format_action: (2,) normalized finger command moved by speed * sign(command)."""
    return jnp.clip(finger_action + jnp.array([-1.0, 1.0]) * speed * jnp.sign(command), -1.0, 1.0)


def actuator_command(s: ArmState, idx: RobotIndices, p: osc.OSCParams, goal_pos, goal_ori, finger_action,
                     nu: int) -> jnp.ndarray:
    """(nu,) ctrl: clipped OSC torques on the arm actuators, finger targets on the gripper's."""
    tau = osc.torques(p, goal_pos, goal_ori, s.ee_pos, s.ee_mat, s.ee_vel, s.ee_angvel, s.jac_pos, s.jac_ori,
                      s.mass, s.bias, s.joint_pos, s.joint_vel)
    ctrl = jnp.zeros((nu,), tau.dtype).at[idx.arm_actuators].set(tau)
    return ctrl.at[idx.gripper_actuators].set(idx.gripper_ctrl_mid + idx.gripper_ctrl_half * finger_action)
