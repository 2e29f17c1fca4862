"""JAX port of robosuite 1.4's OSC_POSE controller (controllers/osc.py, utils/control_utils.py).

Fixed impedance, delta commands, position/orientation uncoupled, no interpolator and no goal
limits: the configuration LIBERO runs (robosuite's packaged osc_pose.json). All functions are pure
and shape-polymorphic only through vmap; shapes below are for one world, n = arm joints (7).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from svla_jax.sim.symmetric_pinv import symmetric_pinv

NULLSPACE_KP = 10.0  # control_utils.nullspace_torques' default joint_kp, which OSC uses


class OSCParams(NamedTuple):
    kp: jnp.ndarray  # (6,) position then orientation stiffness
    kd: jnp.ndarray  # (6,) damping, 2 sqrt(kp) damping_ratio
    input_min: jnp.ndarray  # (6,)
    input_max: jnp.ndarray  # (6,)
    output_min: jnp.ndarray  # (6,)
    output_max: jnp.ndarray  # (6,)
    torque_min: jnp.ndarray  # (n,)
    torque_max: jnp.ndarray  # (n,)
    initial_joint: jnp.ndarray  # (n,) nullspace posture target
    uncouple_pos_ori: bool


def params_from_meta(osc: dict) -> OSCParams:
    """OSCParams from a scene's meta['osc'] (values read from the live robosuite controller)."""
    f = lambda k: jnp.asarray(osc[k], jnp.float32)  # noqa: E731
    return OSCParams(f("kp"), f("kd"), f("input_min"), f("input_max"), f("output_min"), f("output_max"),
                     f("torque_min"), f("torque_max"), f("initial_joint"), bool(osc["uncouple_pos_ori"]))


def scale_action(p: OSCParams, arm_action: jnp.ndarray) -> jnp.ndarray:
    """(6,) normalized command -> (6,) metric delta (m, rad): Controller.scale_action."""
    scale = jnp.abs(p.output_max - p.output_min) / jnp.abs(p.input_max - p.input_min)
    out_mid = (p.output_max + p.output_min) / 2.0
    in_mid = (p.input_max + p.input_min) / 2.0
    return (jnp.clip(arm_action, p.input_min, p.input_max) - in_mid) * scale + out_mid


def axis_angle_to_matrix(rotvec: jnp.ndarray) -> jnp.ndarray:
    """(3,) axis * angle -> (3, 3) rotation (robosuite's quat2mat(axisangle2quat(v)), Rodrigues form)."""
    angle_sq = jnp.sum(rotvec * rotvec)
    is_zero = angle_sq == 0.0
    angle = jnp.sqrt(jnp.where(is_zero, 1.0, angle_sq))
    axis = jnp.where(is_zero, jnp.zeros(3), rotvec / angle)
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = jnp.where(is_zero, 0.0, jnp.sin(angle)), jnp.where(is_zero, 1.0, jnp.cos(angle))
    return jnp.eye(3) + s * k + (1.0 - c) * (k @ k)


def set_goal(p: OSCParams, arm_action: jnp.ndarray, ee_pos: jnp.ndarray, ee_mat: jnp.ndarray,
             goal_ori: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """OSC.set_goal: (goal_pos (3,), goal_ori (3, 3)) for a new policy command.

    As in robosuite, the orientation goal is replaced only when some rotation component of the
    scaled command is non-zero; otherwise the previous goal orientation is kept.
    """
    delta = scale_action(p, arm_action)
    rotate = jnp.any(delta[3:] != 0.0)
    new_ori = axis_angle_to_matrix(delta[3:]) @ ee_mat
    return ee_pos + delta[:3], jnp.where(rotate, new_ori, goal_ori)


def orientation_error(desired: jnp.ndarray, current: jnp.ndarray) -> jnp.ndarray:
    """(3,) axis-angle-like error between (3, 3) rotation matrices (control_utils.orientation_error)."""
    return 0.5 * jnp.sum(jnp.cross(current.T, desired.T), axis=0)


def torques(p: OSCParams, goal_pos, goal_ori, ee_pos, ee_mat, ee_vel, ee_angvel, jac_pos, jac_ori,
            mass, bias, joint_pos, joint_vel) -> jnp.ndarray:
    """OSC.run_controller + torque clipping: (n,) joint torques.

    ee_pos, ee_vel, ee_angvel (3,); ee_mat, goal_ori (3, 3); jac_pos, jac_ori (3, n); mass (n, n)
    is the arm block of the joint-space inertia; bias (n,) is qfrc_bias (gravity + Coriolis).
    """
    force = (goal_pos - ee_pos) * p.kp[:3] - ee_vel * p.kd[:3]
    torque = orientation_error(goal_ori, ee_mat) * p.kp[3:] - ee_angvel * p.kd[3:]
    jac = jnp.concatenate([jac_pos, jac_ori], 0)  # (6, n)
    mass_inv = jnp.linalg.inv(mass)
    # robosuite's np.linalg.pinv of the task-space inertia and of its position / orientation blocks
    # (jac_pos M^-1 jac_pos^T is the top-left block of jac M^-1 jac^T); symmetric_pinv equals
    # jnp.linalg.pinv here without a cuSOLVER SVD per call
    lambda_inv = jac @ mass_inv @ jac.T
    lambda_full = symmetric_pinv(lambda_inv)
    if p.uncouple_pos_ori:
        lambda_pos = symmetric_pinv(lambda_inv[:3, :3])
        lambda_ori = symmetric_pinv(lambda_inv[3:, 3:])
        wrench = jnp.concatenate([lambda_pos @ force, lambda_ori @ torque])
    else:
        wrench = lambda_full @ jnp.concatenate([force, torque])
    jbar = mass_inv @ jac.T @ lambda_full
    nullspace = jnp.eye(jac.shape[1]) - jbar @ jac
    posture = mass @ (NULLSPACE_KP * (p.initial_joint - joint_pos) - 2.0 * jnp.sqrt(NULLSPACE_KP) * joint_vel)
    tau = jac.T @ wrench + bias + nullspace.T @ posture
    return jnp.clip(tau, p.torque_min, p.torque_max)
