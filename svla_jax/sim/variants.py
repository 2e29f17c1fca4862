"""Tasks of one suite as variants of one model: the fields they differ in, per world.

LIBERO's suites often build every task on the same scene. The ten LIBERO-Spatial models differ only in
`body_pos` / `body_quat` (the cabinet's and the stove's placement); the ten LIBERO-Goal models not at all.
mujoco_warp takes such fields with a leading world axis (MJX marks them batchable, `_BATCH_DIM`), so one
MJX program can run worlds of every task: each world carries its task's values of the differing fields in
its state and the model is specialised to them inside the vmapped step (svla_jax.sim.env.Env(variants=...)).
Suites whose tasks differ in anything else (LIBERO-Object's objects, LIBERO-10's scenes) are refused, naming
the first field that differs.
"""
from __future__ import annotations

import mujoco
import numpy as np


class IncompatibleScenesError(ValueError):
    """The scenes differ in a model field that cannot vary per world."""


def _model_arrays(mj_model) -> dict[str, np.ndarray]:
    fields = {}
    for name in dir(mj_model):
        if name.startswith("_"):
            continue
        try:
            value = getattr(mj_model, name)
        except Exception:  # noqa: BLE001  (properties that raise for some models)
            continue
        if isinstance(value, np.ndarray):
            fields[name] = value
    return fields


def batchable_fields() -> set[str]:
    """Model fields mujoco_warp (through MJX) accepts with a leading world axis."""
    from mujoco.mjx.warp import types as mjx_warp_types

    table = mjx_warp_types._BATCH_DIM["Model"]  # noqa: SLF001  (MJX's own record of which fields batch)
    return {name for name, batched in table.items() if batched is True}


def differing_fields(scenes) -> dict[str, np.ndarray]:
    """{field: [len(scenes), ...] values} of the model fields the scenes differ in (empty if none).

    Raises IncompatibleScenesError if they differ in sizes, in a field that cannot vary per world, in their
    robot or controller set-up, or in their number of packaged initial states."""
    base = scenes[0]
    base_arrays = _model_arrays(base.mj_model)
    allowed = batchable_fields()
    differing: dict[str, list[np.ndarray]] = {}
    for scene in scenes[1:]:
        where = f"{scene.task.suite}/{scene.task.task_id} against {base.task.suite}/{base.task.task_id}"
        if scene.init_states.shape != base.init_states.shape:
            raise IncompatibleScenesError(f"{where}: initial states {scene.init_states.shape} and "
                                          f"{base.init_states.shape}")
        for key in ("osc", "arm_qpos_adr", "arm_dof_adr", "gripper_qpos_adr", "eef_site_id", "camera_ids"):
            if scene.meta[key] != base.meta[key]:
                raise IncompatibleScenesError(f"{where}: the robot's meta['{key}'] differs")
        for name, value in _model_arrays(scene.mj_model).items():
            ref = base_arrays.get(name)
            if ref is not None and ref.shape == value.shape and np.array_equal(ref, value):
                continue
            if name.startswith("name") or name.endswith("pathadr") or name == "paths":
                continue  # names, asset paths and their offsets: no physics or pixels
            if ref is None or ref.shape != value.shape:
                raise IncompatibleScenesError(f"{where}: model field {name} has shape "
                                              f"{None if ref is None else ref.shape} and {value.shape}")
            if name not in allowed:
                raise IncompatibleScenesError(f"{where}: model field {name} differs and cannot vary per world")
            differing.setdefault(name, [])
    return {name: np.stack([getattr(s.mj_model, name) for s in scenes]) for name in sorted(differing)}


def static_geom_poses(scenes):
    """(geom_xpos [V, ngeom, 3], geom_xmat [V, ngeom, 3, 3]) float32: each scene's geom poses at qpos0, as
    MJX-warp's make_data computes them (the rows of static bodies' geoms are the ones that stay)."""
    poses, mats = [], []
    for scene in scenes:
        data = mujoco.MjData(scene.mj_model)
        mujoco.mj_kinematics(scene.mj_model, data)
        poses.append(data.geom_xpos.copy())
        mats.append(data.geom_xmat.reshape(-1, 3, 3).copy())
    return np.stack(poses).astype(np.float32), np.stack(mats).astype(np.float32)
