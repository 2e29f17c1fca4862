"""Scripted privileged-state experts for LIBERO tasks: waypoints from object poses, as pure JAX.

    plan = plan_task(scene)                          # static: from the task's BDDL goal and geometry
    memory = init_memory(plan, key)                  # per world (vmap over keys)
    action, memory = act(plan, memory, read_scene(plan, data))   # per world and control step

The goal's clauses become subtasks, done in order. A pick-and-place subtask (On / In) walks these
phases, each a target for the end effector that the OSC_POSE delta command servoes to:

    APPROACH above the grasp point, gripper open, yaw aligned   -> DESCEND to the grasp point
    -> CLOSE the gripper -> LIFT to the carry height (a missed grasp goes back to APPROACH)
    -> CARRY above the place point -> LOWER -> RELEASE -> RETREAT upwards -> next subtask or DONE

Grasps: `top` (fingers across the object's narrowest horizontal side, below its top) for objects
that fit the gripper; `rim` (one finger inside, one outside the wall) for bowls, mugs and other
open vessels wider than the gripper. Each episode draws small perturbations (grasp point, heights,
speed, which side of a rim) from its key, so that demonstrations differ as human ones do.

Everything reads only MuJoCo data fields that C MuJoCo's MjData and mjx.Data share (xpos, xquat,
site_xpos, site_xmat, qpos), so the same expert drives robosuite's LIBERO and our MJX env.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# phases of a subtask
APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT, DONE = range(9)
PHASE_NAMES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat", "done")

GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0  # LIBERO's gripper command
POSITION_SCALE = 0.05  # m per unit of arm command (robosuite's OSC_POSE output_max)
ROTATION_SCALE = 0.5  # rad per unit
MAX_GRIPPER_SPAN = 0.075  # m: widest side the open Panda hand grasps across with margin
VESSEL_WORDS = ("bowl", "mug", "cup", "ramekin")
RIM_SIDES = 8  # directions around a vessel that a rim grasp may take


class UnsupportedTaskError(ValueError):
    """The task's goal has a clause the scripted expert has no primitive for."""


@dataclasses.dataclass(frozen=True)
class ExpertPlan:
    """Static description of a task for the expert (numpy, one row per subtask S)."""

    task: str
    eef_site: int
    gripper_qpos: np.ndarray  # (2,) qpos addresses of the fingers
    body: np.ndarray  # int (S,) object to move
    grasp_rim: np.ndarray  # bool (S,): rim grasp (else top grasp)
    half_extent: np.ndarray  # (S, 3) object's box half sizes in its body frame
    up_axis: np.ndarray  # int (S,) the body axis that points up (most nearly) in the initial state
    center_offset: np.ndarray  # (S, 3) box centre in the body frame
    target_body: np.ndarray  # int (S,) body to place on (-1: a site)
    target_site: np.ndarray  # int (S,) site to place on / in (-1: a body)
    target_half_extent: np.ndarray  # (S, 3) place target's box half sizes (body: its frame; site: its size)
    target_center_offset: np.ndarray  # (S, 3)
    place_inside: np.ndarray  # bool (S,): In(a, region): lower into the region, else set on top
    obstacle_geom: np.ndarray  # int (O,) collision geoms of the other objects and fixtures, kept clear of
    obstacle_half_extent: np.ndarray  # (O, 3) each geom's box half sizes in the geom's frame
    obstacle_center_offset: np.ndarray  # (O, 3) the box centre in the geom's frame
    floor_z: float  # lowest height a fingertip may be sent to

    @property
    def num_subtasks(self) -> int:
        return len(self.body)


def _collision_geoms(mj_model, root: int) -> list[int]:
    return [g for g in range(mj_model.ngeom)
            if mj_model.body_rootid[mj_model.geom_bodyid[g]] == root
            and (mj_model.geom_contype[g] or mj_model.geom_conaffinity[g])]


def body_box(mj_model, mj_data, body: int) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half sizes) of the box around the collision geoms of `body`'s tree, in `body`'s frame."""
    import mujoco

    root = int(mj_model.body_rootid[body])
    rot = mj_data.xmat[body].reshape(3, 3)
    points = []
    for g in _collision_geoms(mj_model, root):
        centre, geom_rot = mj_data.geom_xpos[g], mj_data.geom_xmat[g].reshape(3, 3)
        if mj_model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = mj_model.geom_dataid[g]
            start, count = mj_model.mesh_vertadr[mesh], mj_model.mesh_vertnum[mesh]
            local = mj_model.mesh_vert[start:start + count]
        else:
            box_centre, half = mj_model.geom_aabb[g][:3], mj_model.geom_aabb[g][3:]
            signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
            local = box_centre + signs * half
        points.append((centre + local @ geom_rot.T - mj_data.xpos[body]) @ rot)
    if not points:
        raise UnsupportedTaskError(f"body {mj_model.body(body).name} has no collision geoms")
    points = np.concatenate(points)
    low, high = points.min(0), points.max(0)
    return (low + high) / 2.0, (high - low) / 2.0


def geom_box(mj_model, geom: int) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half sizes) of a collision geom's box in the geom's own frame (meshes: their vertices' box)."""
    import mujoco

    if mj_model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = mj_model.geom_dataid[geom]
        start, count = mj_model.mesh_vertadr[mesh], mj_model.mesh_vertnum[mesh]
        vertices = mj_model.mesh_vert[start:start + count]
        low, high = vertices.min(0), vertices.max(0)
        return (low + high) / 2.0, (high - low) / 2.0
    return np.array(mj_model.geom_aabb[geom][:3]), np.array(mj_model.geom_aabb[geom][3:])


def _settled_data(scene):
    """C MuJoCo data at the scene's initial state 0, forwarded (object frames, not their motion, matter)."""
    import mujoco

    model = scene.mj_model
    data = mujoco.MjData(model)
    flat = scene.init_states[0]
    data.qpos[:] = flat[1:1 + model.nq]
    mujoco.mj_forward(model, data)
    return data


def plan_task(scene) -> ExpertPlan:
    """The expert's plan for a cached scene (svla_jax.sim.scene.Scene); UnsupportedTaskError if a goal
    clause has no primitive here."""
    model, meta = scene.mj_model, scene.meta
    data = _settled_data(scene)
    names = {int(i): name for name, i in meta["object_body_ids"].items()}
    rows = []
    for clause in meta["goal"]:
        kind = clause["kind"]
        if kind not in ("on_object", "on_site", "in_site"):
            raise UnsupportedTaskError(f"{scene.task.suite}/{scene.task.task_id} ({scene.task.name}): goal clause "
                                       f"{kind!r} has no scripted primitive yet (pick-and-place only)")
        body = int(clause["body"])
        centre, half = body_box(model, data, body)
        name = names.get(body, model.body(body).name)
        rim = any(word in name for word in VESSEL_WORDS) or 2 * min(half[0], half[1]) > MAX_GRIPPER_SPAN
        if kind == "on_object":
            target_body, target_site = int(clause["base_body"]), -1
            target_centre, target_half = body_box(model, data, target_body)
        else:
            target_body, target_site = -1, int(clause["site_id"])
            target_centre, target_half = np.zeros(3), np.abs(np.asarray(clause["size"], np.float64))
        up = int(np.argmax(np.abs(data.xmat[body].reshape(3, 3)[2])))
        rows.append((body, rim, half, centre, target_body, target_site, target_half, target_centre,
                     kind == "in_site", up))
    columns = list(zip(*rows))
    moved = {int(model.body_rootid[b]) for b in columns[0]}
    others = {int(model.body_rootid[int(i)]) for i in meta["object_body_ids"].values()} - moved
    obstacles = [g for root in sorted(others) for g in _collision_geoms(model, root)]
    boxes = [geom_box(model, g) for g in obstacles]
    return ExpertPlan(
        task=f"{scene.task.suite}/{scene.task.task_id}", eef_site=int(meta["eef_site_id"]),
        gripper_qpos=np.asarray(meta["gripper_qpos_adr"]),
        body=np.asarray(columns[0], np.int32), grasp_rim=np.asarray(columns[1], bool),
        half_extent=np.asarray(columns[2], np.float32), center_offset=np.asarray(columns[3], np.float32),
        target_body=np.asarray(columns[4], np.int32), target_site=np.asarray(columns[5], np.int32),
        target_half_extent=np.asarray(columns[6], np.float32),
        target_center_offset=np.asarray(columns[7], np.float32), place_inside=np.asarray(columns[8], bool),
        up_axis=np.asarray(columns[9], np.int32),
        obstacle_geom=np.asarray(obstacles, np.int32).reshape(-1),
        obstacle_half_extent=np.asarray([h for _, h in boxes], np.float32).reshape(-1, 3),
        obstacle_center_offset=np.asarray([c for c, _ in boxes], np.float32).reshape(-1, 3),
        floor_z=float(_floor_height(model, data)))


def _floor_height(model, data) -> float:
    """Height of the surface the task's objects rest on (table top or floor): the lowest surface found by a
    ray straight down from each free object's centre, past the object itself."""
    import mujoco

    heights = []
    geom_id = np.zeros(1, np.int32)
    for body in range(1, model.nbody):
        if model.body_parentid[body] == 0 and model.body_jntnum[body] > 0:  # free objects
            start = np.array(data.xpos[body], np.float64)
            distance = mujoco.mj_ray(model, data, start, np.array([0.0, 0.0, -1.0]), None, 1, body, geom_id)
            if distance >= 0:
                heights.append(start[2] - distance)
    return min(heights) if heights else 0.0


class SceneReading(NamedTuple):
    """What the expert reads from the simulator state of one world (see read_scene)."""

    eef_pos: jax.Array  # (3,)
    eef_rot: jax.Array  # (3, 3) columns: the hand's axes in world coordinates
    gripper_qpos: jax.Array  # (2,)
    body_pos: jax.Array  # (S, 3) object of each subtask
    body_rot: jax.Array  # (S, 3, 3)
    target_pos: jax.Array  # (S, 3) place target's frame origin
    target_rot: jax.Array  # (S, 3, 3)
    obstacle_pos: jax.Array  # (O, 3) obstacle geoms' frames
    obstacle_rot: jax.Array  # (O, 3, 3)


def _quat_to_matrix(quat: jax.Array) -> jax.Array:
    """(..., 4) wxyz -> (..., 3, 3)."""
    w, x, y, z = (quat[..., i] for i in range(4))
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def read_scene(plan: ExpertPlan, data) -> SceneReading:
    """The expert's inputs from one world's MuJoCo data (C MuJoCo MjData or mjx.Data, unbatched)."""
    xpos, xquat = jnp.asarray(data.xpos), jnp.asarray(data.xquat)
    site_xpos = jnp.asarray(data.site_xpos)
    site_xmat = jnp.asarray(data.site_xmat).reshape(-1, 3, 3)
    body_rot = _quat_to_matrix(xquat[plan.body])
    has_body = plan.target_body >= 0
    target_body = np.maximum(plan.target_body, 0)
    target_site = np.maximum(plan.target_site, 0)
    target_pos = jnp.where(has_body[:, None], xpos[target_body], site_xpos[target_site])
    target_rot = jnp.where(has_body[:, None, None], _quat_to_matrix(xquat[target_body]), site_xmat[target_site])
    return SceneReading(eef_pos=site_xpos[plan.eef_site], eef_rot=site_xmat[plan.eef_site],
                        gripper_qpos=jnp.asarray(data.qpos)[plan.gripper_qpos], body_pos=xpos[plan.body],
                        body_rot=body_rot, target_pos=target_pos, target_rot=target_rot,
                        obstacle_pos=jnp.asarray(data.geom_xpos)[plan.obstacle_geom],
                        obstacle_rot=jnp.asarray(data.geom_xmat).reshape(-1, 3, 3)[plan.obstacle_geom])


class Memory(NamedTuple):
    """The expert's per-world state between control steps."""

    subtask: jax.Array  # () int32
    phase: jax.Array  # () int32
    timer: jax.Array  # () int32: control steps spent in the phase
    retries: jax.Array  # () int32: missed grasps so far
    integral: jax.Array  # (3,) accumulated position error of the phase (m): removes the OSC's steady-state offset
    side: jax.Array  # () int32: rim side chosen during the approach, kept from the descent on
    prev_z: jax.Array  # () the hand's height at the previous step (a stalled descent has met a surface)
    prev_obj: jax.Array  # (3,) the object's centre at the previous step (a carried object swings)
    grasp_z: jax.Array  # () the hand's height when it closed: carrying starts at least a little above it
    rim_noise: jax.Array  # (RIM_SIDES,) float32: random preference among the rim's grasp sides (breaks ties)
    jitter: jax.Array  # (3,) grasp point perturbation (m)
    place_jitter: jax.Array  # (2,) place point perturbation (m)
    carry_lift: jax.Array  # () extra carry height (m)
    speed: jax.Array  # () scale of the arm command
    key: jax.Array  # PRNG key for per-step noise


def init_memory(plan: ExpertPlan, key: jax.Array, perturb: float = 1.0) -> Memory:
    """A fresh expert for one episode; `perturb` scales the episode's random perturbations (0: none)."""
    keys = jax.random.split(key, 6)
    return Memory(
        subtask=jnp.zeros((), jnp.int32), phase=jnp.zeros((), jnp.int32), timer=jnp.zeros((), jnp.int32),
        retries=jnp.zeros((), jnp.int32), integral=jnp.zeros(3, jnp.float32), side=jnp.zeros((), jnp.int32),
        prev_z=jnp.zeros((), jnp.float32), prev_obj=jnp.zeros(3, jnp.float32), grasp_z=jnp.zeros((), jnp.float32),
        rim_noise=perturb * jax.random.uniform(keys[0], (RIM_SIDES,), maxval=0.01),
        jitter=perturb * jax.random.uniform(keys[1], (3,), minval=-1.0, maxval=1.0) * jnp.array([0.004, 0.004, 0.003]),
        place_jitter=perturb * jax.random.uniform(keys[2], (2,), minval=-0.006, maxval=0.006),
        carry_lift=perturb * jax.random.uniform(keys[3], (), minval=0.0, maxval=0.03),
        speed=1.0 + perturb * jax.random.uniform(keys[4], (), minval=-0.15, maxval=0.15),
        key=keys[5])


def _rotation_error(current: jax.Array, desired: jax.Array) -> jax.Array:
    """(3,) axis * angle (world frame) of the rotation desired @ current^T."""
    rel = desired @ current.T
    cos = jnp.clip((jnp.trace(rel) - 1.0) / 2.0, -1.0, 1.0)
    angle = jnp.arccos(cos)
    axis = jnp.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    sin = jnp.sin(angle)
    return jnp.where(sin > 1e-4, axis * angle / (2.0 * jnp.where(sin > 1e-4, sin, 1.0)), axis / 2.0)


def _down_rotation(yaw: jax.Array) -> jax.Array:
    """The hand pointing down with its finger axis (site x) at `yaw` about world z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


# The finger axis' yaw is taken mod pi (a two-finger hand is the same turned by half a turn), in a window
# around the reset posture's pi/2 that leans towards larger yaw: turning the hand clockwise (smaller yaw)
# drives the Panda's wrist joint towards its limit, sooner when the arm reaches left.
YAW_WINDOW = (np.pi / 6, np.pi / 6 + np.pi)


def _finger_yaw(angle: jax.Array) -> jax.Array:
    """A finger-axis direction's angle, mod pi, into YAW_WINDOW."""
    return (angle - YAW_WINDOW[0]) % jnp.pi + YAW_WINDOW[0]


def _world_box(pos, rot, centre, half):
    """World centre and axis-aligned half sizes of a box given in a body frame."""
    return pos + rot @ centre, jnp.abs(rot) @ half


def _rim_grasp(plan: ExpertPlan, scene: SceneReading, memory: Memory, obj_centre, obj_rot, half, obj_half):
    """(grasp point, hand yaw, side index) of a rim grasp on the current subtask's vessel.

    Of RIM_SIDES directions around the vessel, the one whose outer finger, at the fingertips' height, is
    furthest from every other object's collision geoms (a bowl in a drawer has room on two sides only); the
    finger axis radial there. The side is chosen while approaching and kept from the descent on.
    """
    i = memory.subtask
    obj_top = obj_centre[2] + obj_half[2]
    radius = jnp.maximum(obj_half[0], obj_half[1])
    angles = jnp.arange(RIM_SIDES) * (2 * jnp.pi / RIM_SIDES)
    sides = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
    outer_finger = jnp.concatenate([obj_centre[:2] + sides * (radius + 0.03),
                                    jnp.full((RIM_SIDES, 1), obj_top - 0.035)], -1)  # [sides, 3]
    if plan.obstacle_geom.size:
        local = jnp.einsum("oji,soj->soi", scene.obstacle_rot, outer_finger[:, None] - scene.obstacle_pos[None])
        gaps = jnp.maximum(jnp.abs(local - jnp.asarray(plan.obstacle_center_offset))
                           - jnp.asarray(plan.obstacle_half_extent), 0.0)
        clearance = jnp.min(jnp.linalg.norm(gaps, axis=-1), axis=1)
    else:
        clearance = jnp.ones(RIM_SIDES)
    # sides along y need no wrist turn; the sides facing the robot fold the arm near its joint limits
    preference = 0.01 * jnp.abs(sides[:, 1]) - 0.03 * jnp.maximum(-sides[:, 0], 0.0) ** 2
    side = jnp.where(memory.phase == APPROACH,
                     jnp.argmax(jnp.minimum(clearance, 0.03) + preference + memory.rim_noise), memory.side)
    rim_dir = jnp.concatenate([sides[side], jnp.zeros(1)])
    # the rim point in the vessel's own frame: it may sit tilted (a bowl resting on a ramekin)
    up_index = jnp.asarray(plan.up_axis)[i]
    up = obj_rot[:, up_index] * jnp.sign(obj_rot[2, up_index])
    local_radius = jnp.max(jnp.where(jnp.arange(3) == up_index, 0.0, half))
    radial = rim_dir - jnp.dot(rim_dir, up) * up
    radial = radial / jnp.linalg.norm(radial)
    point = obj_centre + (local_radius - 0.012) * radial + (half[up_index] - 0.022) * up
    return point, _finger_yaw(angles[side]), side


def act(plan: ExpertPlan, memory: Memory, scene: SceneReading) -> tuple[jax.Array, Memory]:
    """One control step for one world: (7,) LIBERO command and the updated memory."""
    i = memory.subtask
    half = jnp.asarray(plan.half_extent)[i]
    obj_rot = scene.body_rot[i]
    obj_centre, obj_half = _world_box(scene.body_pos[i], obj_rot, jnp.asarray(plan.center_offset)[i], half)
    obj_top, obj_bottom = obj_centre[2] + obj_half[2], obj_centre[2] - obj_half[2]
    rim = jnp.asarray(plan.grasp_rim)[i]

    # grasp yaw: finger axis across the narrowest horizontal side of the object (top grasp), or radial at the
    # chosen side (rim grasp)
    horizontal = jnp.abs(obj_rot[2, :]) < 0.7  # body axes lying in the horizontal plane
    narrow = jnp.argmin(jnp.where(horizontal, half, jnp.inf))
    narrow_dir = obj_rot[:, narrow]
    top_yaw = _finger_yaw(jnp.arctan2(narrow_dir[1], narrow_dir[0]))
    round_object = jnp.abs(jnp.sort(jnp.where(horizontal, half, jnp.inf))[0]
                           - jnp.sort(jnp.where(horizontal, half, jnp.inf))[1]) < 0.004
    base_yaw = jnp.float32(np.pi / 2)  # the reset posture's finger axis (world y)

    rim_point, rim_yaw, side = _rim_grasp(plan, scene, memory, obj_centre, obj_rot, half, obj_half)
    top_depth = jnp.clip(obj_half[2] * 2 * 0.5, 0.008, 0.035)
    top_point = obj_centre.at[2].set(jnp.maximum(obj_top - top_depth, plan.floor_z + 0.012))
    grasp_point = jnp.where(rim, rim_point, top_point) + memory.jitter
    grasp_yaw = jnp.where(rim, rim_yaw, jnp.where(round_object, base_yaw, top_yaw))

    # place point: the object's box centre over the target's, its bottom just above the target's top
    # (On) or low inside the region (In); the hand keeps its offset from the object's centre
    target_pos, target_rot = scene.target_pos[i], scene.target_rot[i]
    has_body = jnp.asarray(plan.target_body)[i] >= 0
    tgt_centre, tgt_half = _world_box(target_pos, target_rot, jnp.asarray(plan.target_center_offset)[i],
                                      jnp.asarray(plan.target_half_extent)[i])
    tgt_centre = jnp.where(has_body, tgt_centre, target_pos)
    inside = jnp.asarray(plan.place_inside)[i]
    tgt_top = tgt_centre[2] + tgt_half[2]
    # (a box around a tilted object reaches lower than the object: aim a little below the surface and stop
    # where the descent stalls)
    drop_bottom = jnp.where(inside, tgt_centre[2] - tgt_half[2] + 0.03, tgt_top - 0.01)
    hand_from_centre = scene.eef_pos - obj_centre
    hand_above_bottom = scene.eef_pos[2] - obj_bottom
    place_xy = tgt_centre[:2] + memory.place_jitter + hand_from_centre[:2]
    place_point = jnp.concatenate([place_xy, (drop_bottom + hand_above_bottom)[None]])
    # carried with its bottom above the target and 10 cm above the surface (clear of the other objects)
    carry_bottom = jnp.maximum(tgt_top + 0.05, plan.floor_z + 0.10) + memory.carry_lift
    carry_z = jnp.maximum(carry_bottom + hand_above_bottom, memory.grasp_z + 0.06)

    phase, timer = memory.phase, memory.timer
    pos, gripper = scene.eef_pos, scene.gripper_qpos
    finger_gap = jnp.abs(gripper[0] - gripper[1])
    above_grasp = grasp_point + jnp.array([0.0, 0.0, 0.08])
    targets = jnp.stack([
        above_grasp,  # APPROACH
        grasp_point,  # DESCEND
        pos,  # CLOSE: hold
        jnp.concatenate([pos[:2], carry_z[None]]),  # LIFT
        jnp.concatenate([place_xy, carry_z[None]]),  # CARRY
        place_point,  # LOWER
        pos,  # RELEASE
        jnp.concatenate([pos[:2], (place_point[2] + 0.10)[None]]),  # RETREAT
        pos,  # DONE
    ])
    target = targets[phase]
    error = target - pos
    desired_rot = _down_rotation(grasp_yaw)
    rot_error = _rotation_error(scene.eef_rot, desired_rot)

    # phase transitions
    xy_err, z_err = jnp.linalg.norm(error[:2]), jnp.abs(error[2])
    yaw_ok = jnp.linalg.norm(rot_error) < 0.08
    missed = finger_gap < 0.004  # fingers closed on nothing
    advance = jnp.select(
        [phase == APPROACH, phase == DESCEND, phase == CLOSE, phase == LIFT, phase == CARRY, phase == LOWER,
         phase == RELEASE, phase == RETREAT],
        [((xy_err < 0.008) & (z_err < 0.015) & yaw_ok) | (timer > 80),
         ((xy_err < 0.006) & (z_err < 0.005)) | (timer > 30),
         timer >= 10,
         error[2] < 0.015,
         ((xy_err < 0.01) & (jnp.linalg.norm(obj_centre - memory.prev_obj) < 0.002)) | (timer > 60),
         (z_err < 0.008) | (timer > 40) | ((timer > 5) & (memory.prev_z - pos[2] < 0.0005)),
         timer >= 5,
         z_err < 0.02],
        False)
    lost = ((phase == LIFT) | (phase == CARRY)) & missed & (timer > 1)
    last = memory.subtask + 1 >= plan.num_subtasks
    next_phase = jnp.where(phase == RETREAT, jnp.where(last, DONE, APPROACH), phase + 1)
    new_phase = jnp.where(lost, APPROACH, jnp.where(advance, next_phase, phase))
    new_subtask = jnp.where(advance & (phase == RETREAT) & ~last, memory.subtask + 1, memory.subtask)
    changed = new_phase != phase

    # command: proportional-integral servo (the OSC alone leaves a centimetre-scale offset under small
    # commands), slower when close to objects
    integral = jnp.clip(memory.integral + error, -0.05, 0.05)
    z_gain = jnp.where((phase == DESCEND) | (phase == LOWER), 0.8, 1.5)
    gain = jnp.stack([1.5, 1.5, z_gain]) * memory.speed
    arm = jnp.clip((error + 0.3 * integral) / POSITION_SCALE * gain, -1.0, 1.0)
    # descents at half speed: a fast drop pulls the arm off its xy target at long reach
    slow_z = (phase == DESCEND) | (phase == LOWER)
    arm = arm.at[2].set(jnp.where(slow_z, jnp.clip(arm[2], -0.5, 0.5), arm[2]))
    arm = jnp.where((phase == CLOSE) | (phase == RELEASE) | (phase == DONE), 0.0, arm)
    rot = jnp.clip(rot_error / ROTATION_SCALE, -1.0, 1.0)
    rot = jnp.where(phase == DONE, 0.0, rot)
    closed = (phase == CLOSE) | (phase == LIFT) | (phase == CARRY) | (phase == LOWER)
    grip = jnp.where(closed, GRIPPER_CLOSE, GRIPPER_OPEN)
    key, noise_key = jax.random.split(memory.key)
    free_motion = (phase == APPROACH) | (phase == CARRY) | (phase == RETREAT)
    noise = jnp.where(free_motion, 0.03 * jax.random.normal(noise_key, (3,)), 0.0)
    action = jnp.concatenate([jnp.clip(arm + noise, -1.0, 1.0), rot, grip[None]]).astype(jnp.float32)
    memory = memory._replace(subtask=new_subtask, phase=new_phase, timer=jnp.where(changed, 0, timer + 1),
                             retries=memory.retries + lost.astype(jnp.int32), key=key,
                             integral=jnp.where(changed, 0.0, integral), side=side.astype(jnp.int32),
                             prev_z=pos[2], prev_obj=obj_centre,
                             grasp_z=jnp.where(phase == CLOSE, pos[2], memory.grasp_z))
    return action, memory
