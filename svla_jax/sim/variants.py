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

from svla_jax.sim.scene import model_arrays


class IncompatibleScenesError(ValueError):
    """The scenes differ in a model field that cannot vary per world."""


# The fields a world may carry its own values of: poses, which mujoco_warp reads per world (MJX marks them
# batchable, `_BATCH_DIM`) and the env sets the static geoms' poses from at reset. Others that MJX could batch
# (colours, sizes, materials, lights) the renderer would still take from the first scene.
PER_WORLD_FIELDS = ("body_pos", "body_quat", "geom_pos", "geom_quat")
# meta the env reads from the first scene for every world; a task's own identity and goal may differ
PER_TASK_META = ("task_id", "task_name", "language", "goal")


def batchable_fields() -> set[str]:
    """PER_WORLD_FIELDS that mujoco_warp (through MJX) accepts with a leading world axis."""
    from mujoco.mjx.warp import types as mjx_warp_types

    table = mjx_warp_types._BATCH_DIM["Model"]  # noqa: SLF001  (MJX's own record of which fields batch)
    return {name for name in PER_WORLD_FIELDS if table.get(name) is True}


def _numbers(struct) -> dict[str, np.ndarray]:
    """The numeric attributes of an MjOption or MjStatistic."""
    out = {}
    for name in dir(struct):
        if not name.startswith("_"):
            value = getattr(struct, name)
            if isinstance(value, (int, float, np.ndarray)):
                out[name] = np.asarray(value)
    return out


def differing_fields(scenes) -> dict[str, np.ndarray]:
    """{field: [len(scenes), ...] values} of the model fields the scenes differ in (empty if none).

    Raises IncompatibleScenesError if they differ in sizes, in a field that cannot vary per world, in their
    robot or controller set-up, or in their number of packaged initial states."""
    base = scenes[0]
    base_arrays = model_arrays(base.mj_model)
    allowed = batchable_fields()
    differing: dict[str, list[np.ndarray]] = {}
    for scene in scenes[1:]:
        where = f"{scene.task.suite}/{scene.task.task_id} against {base.task.suite}/{base.task.task_id}"
        if scene.init_states.shape != base.init_states.shape:
            raise IncompatibleScenesError(f"{where}: initial states {scene.init_states.shape} and "
                                          f"{base.init_states.shape}")
        for name, value in model_arrays(scene.mj_model).items():
            ref = base_arrays.get(name)
            if ref is not None and ref.shape == value.shape and np.array_equal(ref, value):
                continue
            if name.startswith("name") or name.endswith("pathadr") or name == "paths":
                continue  # names, asset paths and their offsets: no physics or pixels
            if ref is None or ref.shape != value.shape:
                raise IncompatibleScenesError(f"{where}: model field {name} has shape "
                                              f"{None if ref is None else ref.shape} and {value.shape}")
            if name not in allowed:
                raise IncompatibleScenesError(f"{where}: model field {name} differs and cannot vary per world "
                                              f"(only {', '.join(sorted(allowed))} can)")
            differing.setdefault(name, [])
        for key in sorted(set(base.meta) | set(scene.meta)):
            if key not in PER_TASK_META and scene.meta.get(key) != base.meta.get(key):
                raise IncompatibleScenesError(f"{where}: meta['{key}'] differs (the robot, objects or controller)")
        for struct in ("opt", "stat"):
            ours, theirs = _numbers(getattr(base.mj_model, struct)), _numbers(getattr(scene.mj_model, struct))
            for name in ours:
                if not np.array_equal(ours[name], theirs.get(name)):
                    raise IncompatibleScenesError(f"{where}: model {struct}.{name} differs")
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
