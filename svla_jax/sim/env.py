"""A LIBERO task as a pure-functional MJX (impl='warp') environment.

`reset(index_or_key) -> State` and `step(state, action) -> State` are pure and vmappable
(brax / mujoco_playground style). The mjx.Model is closed over, never passed as an argument.
Batched rollouts: `lax.scan` over `vmap(step)`, with `num_worlds` given at construction because
MJX-warp sizes one contact buffer for all worlds.

One control step (20 Hz) = `substeps` (25) physics steps of 2 ms, as robosuite runs it: the OSC
goal is set once from the state at the start of the step; every substep recomputes the OSC
torques and the gripper ramp from the current state, then steps the physics.

Substep (`substep="split"`, the default): the data already holds MuJoCo's step1 (kinematics,
contacts, constraints, mass matrix, bias forces) at the current qpos/qvel; the controller reads it
and sets ctrl; step2 (actuation, constraint solve, integration); step1 at the new state. That is
robosuite's forward -> controller -> mj_step with one constraint pipeline per substep instead of two
(see split_step.py). `substep="forward_step"` is the older ctrl -> mjx.step -> mjx.forward, and is
used when the split bridge is unavailable for the installed mujoco.

Solver: by default the scene's own `mj_model.opt` (LIBERO: Newton, elliptic cones, 100 iterations,
ls_iterations 50, tolerance 1e-8). `Env(..., solver="fast")` or `"safe"` (SOLVER_PRESETS) or the keyword
overrides `solver_iterations`, `ls_iterations`, `tolerance`, `jacobian`, `sleep` (MuJoCo's island
sleeping, off in LIBERO's scenes), `ccd_iterations` (GJK / EPA's cap in convex collision) apply to a
copy of the MjModel before `mjx.put_model`; the values in use are in `env.solver`. docs/SIM.md has the
fidelity sweep behind the preset, and sleep's.

Several tasks in one program: `Env(scene, variants=[scene_b, ...])` runs worlds of every listed task of a
suite; reset index v * N + i (`init_index(v, i)`) is task v's packaged initial state i. The tasks must share
the model but for per-world fields (svla_jax/sim/variants.py: LIBERO-Spatial's fixture poses); each world
carries its task's values in its State, the static geoms' poses are set at reset (MJX-warp computes them in
make_data only), `success` judges each world by its own task's goal, and the render cache is off.

Images: `render(states)` through render.CameraRenderer, whose static background cache for
world-fixed cameras (`render_cache=True`, the default) gives the same images as a full trace, faster.

Several envs in one process (eval.main's tasks, bench.sim_speed's settings): a dropped env lives on in
reference cycles until Python's cyclic collector runs, and on a GPU that may be while warp captures the
next env's CUDA graph, where freeing the old renderer's textures is an illegal operation that aborts the
capture (seen on an H100: "Warp CUDA error 900: operation not permitted when stream is capturing", then
error 901 and a crash). So `Env()` and the first render collect garbage first (`release_dropped_envs`),
which covers both `env = make_env(...)` in a loop and one env per function call.
"""
from __future__ import annotations

import copy
import gc
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from svla_jax.sim import bddl_goal, controller, osc, split_step
from svla_jax.sim.render import (RENDER_BLOCK_DIM, RENDER_MESH_BVH_LEAF_SIZE, check_block_dim, check_mesh_bvh,
                                 check_mesh_bvh_leaf_size)
from svla_jax.sim.scene import Scene
from svla_jax.sim.variants import differing_fields, static_geom_poses

ACTION_DIM = 7  # LIBERO: 3 position delta, 3 axis-angle delta (both normalized to [-1, 1]), gripper
SUBSTEP_MODES = ("split", "forward_step")
# Named solver settings for Env(solver=...): overrides of the scene's mj_model.opt. "default" keeps
# the scene's values (LIBERO: 100 iterations, ls_iterations 50, tolerance 1e-8). "fast" is the
# cheapest iteration cap of the docs/SIM.md sweep whose 100-step scripted fidelity against robosuite
# stayed within a fifth of the limits (5 mm eef, 1 cm objects) on task 0 of all four suites (worst:
# LIBERO-10, 6.5 um eef / 0.95 mm objects, 9.9 um / 1.65 mm in the 2026-12-22 rerun; 5 iterations gave
# 2.1 mm on LIBERO-Object).
# "safe" (20) matched the default to the printed digits wherever it was run (spatial, LIBERO-10, whose
# scripted run needs up to 16 iterations).
SOLVER_PRESETS = {
    "default": {},
    "fast": {"iterations": 10},
    "safe": {"iterations": 20},
}

# mujoco_warp's per-world overflow bits (its types.OverflowType) for the two buffers Env sizes, each
# with the Env argument that sizes it. mujoco_warp latches them in data._impl.overflow from reset on
# and drops the rows or contacts that do not fit, so an overflowed world's physics is wrong from then.
BUFFER_OVERFLOW_BITS = {
    "constraints_per_world": 0b00011,  # NEFC, NJMAX_NNZ: constraint rows
    "contacts_per_world": 0b11100,  # BROADPHASE, NARROWPHASE, CCD: the contact buffer all worlds share
}


# opt.jacobian: MuJoCo's layout of the constraint Jacobian. "auto" (the scenes' own) is sparse above 32
# dofs in MJX-warp, i.e. for every LIBERO scene (37-57 dofs); the same physics either way, but not the
# same GPU kernels.
JACOBIAN_LAYOUTS = {"dense": mujoco.mjtJacobian.mjJAC_DENSE, "sparse": mujoco.mjtJacobian.mjJAC_SPARSE,
                    "auto": mujoco.mjtJacobian.mjJAC_AUTO}


# mjx.Model fields that nothing inside a trace reads: the render contexts take the textures and texture
# coordinates from the MjModel (render.CameraRenderer), and no physics kernel uses them. MJX keeps an
# impl='warp' Model's arrays as NumPy and hashes every one at each pytree flatten (its dataclasses'
# content hash, zlib.crc32), hundreds of times in one traced rollout; these two fields are 87% of
# LIBERO-Spatial task 0's model bytes (194 of 223 MB). Emptied, the rollout's trace took 6.1 s instead of
# 14.8 s on the development CPU, with the same outputs bit for bit (docs/BENCHMARKS.md, "Evaluation").
RENDER_ONLY_FIELDS = ("tex_data", "mesh_texcoord")


def without_render_only_fields(mx):
    """`mx` with each RENDER_ONLY_FIELDS array replaced by an empty one of its dtype and trailing shape."""
    empty = {name: np.zeros((0,) + getattr(mx, name).shape[1:], getattr(mx, name).dtype)
             for name in RENDER_ONLY_FIELDS if isinstance(getattr(mx, name, None), np.ndarray)}
    return mx.replace(**empty)


def solver_model(mj_model, solver: str = "default", *, solver_iterations: int | None = None,
                 ls_iterations: int | None = None, tolerance: float | None = None, jacobian: str | None = None,
                 sleep: bool | None = None, ccd_iterations: int | None = None):
    """(model, settings): `mj_model`, or a copy of it with the preset / overrides applied to its opt.

    Explicit keyword values win over the preset's; None keeps the preset's or the scene's value.
    jacobian: a key of JACOBIAN_LAYOUTS. sleep: MuJoCo's island sleeping (opt.enableflags' mjENBL_SLEEP;
    LIBERO's scenes have it off). A body tree at rest (speed under opt.sleep_tolerance for a while)
    stops being simulated until an awake body touches it, so its contacts and constraint rows drop out
    of the solve. That changes the physics slightly; docs/SIM.md has its fidelity against robosuite.
    ccd_iterations: opt.ccd_iterations, the iteration cap of GJK and EPA in convex-convex collision
    (MuJoCo's default 35, LIBERO's too); MJX-warp compiles it into its narrowphase kernels, where the
    slowest pair of a thread block sets the block's time. robosuite (C MuJoCo) keeps the scene's cap.
    `settings` holds the values in use plus the preset's name. The given model is never modified.
    """
    if solver not in SOLVER_PRESETS:
        raise ValueError(f"solver must be one of {tuple(SOLVER_PRESETS)}, got {solver!r}")
    wanted = dict(SOLVER_PRESETS[solver])
    for key, value in (("iterations", solver_iterations), ("ls_iterations", ls_iterations),
                       ("tolerance", tolerance), ("ccd_iterations", ccd_iterations)):
        if value is not None:
            wanted[key] = value
    for key in ("iterations", "ls_iterations", "ccd_iterations"):
        if key in wanted and (int(wanted[key]) != wanted[key] or wanted[key] < 1):
            raise ValueError(f"{key} must be a positive integer, got {wanted[key]!r}")
    if "tolerance" in wanted and not float(wanted["tolerance"]) >= 0.0:
        raise ValueError(f"tolerance must be >= 0, got {wanted['tolerance']!r}")
    if jacobian is not None:
        if jacobian not in JACOBIAN_LAYOUTS:
            raise ValueError(f"jacobian must be one of {tuple(JACOBIAN_LAYOUTS)}, got {jacobian!r}")
        wanted["jacobian"] = int(JACOBIAN_LAYOUTS[jacobian])
    if sleep is not None:
        if not isinstance(sleep, (bool, np.bool_)):
            raise ValueError(f"sleep must be True, False or None (the scene's setting), got {sleep!r}")
        if sleep and mj_model.opt.solver != mujoco.mjtSolver.mjSOL_NEWTON:
            raise ValueError(f"sleep=True needs the Newton solver (MJX-warp's sleeping supports no other); "
                             f"this scene uses {mujoco.mjtSolver(mj_model.opt.solver).name}")
        flags, bit = int(mj_model.opt.enableflags), int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        wanted["enableflags"] = flags | bit if sleep else flags & ~bit
    changed = {k: v for k, v in wanted.items() if getattr(mj_model.opt, k) != v}
    if changed:
        mj_model = copy.copy(mj_model)  # the scene's model (cached by load_scene's caller) stays as it is
        for key, value in changed.items():
            setattr(mj_model.opt, key, float(value) if key == "tolerance" else int(value))
    opt = mj_model.opt
    settings = {"preset": solver, "iterations": int(opt.iterations), "ls_iterations": int(opt.ls_iterations),
                "ccd_iterations": int(opt.ccd_iterations), "tolerance": float(opt.tolerance),
                "solver": mujoco.mjtSolver(opt.solver).name[len("mjSOL_"):],
                "cone": mujoco.mjtCone(opt.cone).name[len("mjCONE_"):],
                "jacobian": mujoco.mjtJacobian(opt.jacobian).name[len("mjJAC_"):],
                "sleep": bool(opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP),
                "overridden": sorted(changed)}
    return mj_model, settings


class State(NamedTuple):
    """One world's (or, with leading axes, a batch's) environment state."""

    # physics: kinematics, contacts, constraints, mass matrix and bias forces at the current
    # qpos/qvel (after reset: a full forward; after step, in "split" mode, step1, so acceleration-stage
    # fields such as qacc and efc forces are those of the last substep's solve)
    data: mjx.Data
    goal_ori: jnp.ndarray  # (3, 3) OSC orientation goal, kept across zero-rotation commands
    finger_action: jnp.ndarray  # (2,) robosuite's ramped normalized finger command
    step: jnp.ndarray  # () int32 control steps since reset
    bad_action: jnp.ndarray  # () bool: a non-finite action was received (and replaced by zeros)
    stale_controller: jnp.ndarray  # () bool: next step uses robosuite's cached reset-pose arm state
    variant: jnp.ndarray  # () int32: which of Env.variants (tasks) this world runs
    model_fields: dict  # the world's values of the model fields its variant differs in ({} for one task)


def _axis_angle_from_wxyz(quat: jnp.ndarray) -> jnp.ndarray:
    """(4,) wxyz quaternion -> (3,) axis * angle, as robosuite's quat2axisangle on the xyzw form."""
    w = jnp.clip(quat[0], -1.0, 1.0)
    den = jnp.sqrt(1.0 - w * w)
    return jnp.where(den > 1e-7, quat[1:] * 2.0 * jnp.arccos(w) / jnp.where(den > 1e-7, den, 1.0), 0.0)


def release_dropped_envs() -> None:
    """Frees dropped envs (and their warp textures and buffers) now, outside any CUDA graph capture.

    ~0.3 s with torch and jax loaded; called once per Env and once per renderer build, never per step."""
    gc.collect()


class Env:
    """See module docstring. Build with `svla_jax.sim.make_env`."""

    def __init__(self, scene: Scene, num_worlds: int = 1, contacts_per_world: int = 256,
                 constraints_per_world: int = 1024, image_size: int = 256,
                 cameras: tuple = ("agentview", "robot0_eye_in_hand"), protocol_flip: bool = True,
                 substep: str = "split", solver: str = "default", solver_iterations: int | None = None,
                 ls_iterations: int | None = None, tolerance: float | None = None, jacobian: str | None = None,
                 sleep: bool | None = None, ccd_iterations: int | None = None, render_cache: bool = True,
                 render_mesh_bvh: str | None = None, render_block_dim: int | None = RENDER_BLOCK_DIM,
                 render_mesh_bvh_leaf_size: int | None = RENDER_MESH_BVH_LEAF_SIZE, variants=None):
        release_dropped_envs()
        self.scene = scene
        # several tasks of one suite in one program (svla_jax/sim/variants.py): scene and variants[1:] share the
        # model but for fields that vary per world; a world's variant follows from its reset index
        self.variants = (scene,) + tuple(v for v in (variants or ()) if v is not scene)
        fields = differing_fields(self.variants) if len(self.variants) > 1 else {}
        self._variant_fields = {name: jnp.asarray(value, jnp.float32) for name, value in fields.items()}
        # mujoco_warp poses the geoms of static bodies once, in make_data, from the model it is given (its
        # kinematics skips them), so each variant's are set at reset
        self._variant_geom_poses = (tuple(jnp.asarray(a) for a in static_geom_poses(self.variants))
                                    if self._variant_fields else None)
        if self._variant_fields and render_cache:
            # the cached background is one world's; the tasks place their static fixtures differently
            render_cache = False
        self.render_cache = bool(render_cache)  # render.CameraRenderer's cache_static
        # render.CameraRenderer's mesh_bvh / block_dim / mesh_bvh_leaf_size: how fast rays find their surface,
        # not which one (None: mujoco_warp's)
        check_mesh_bvh(render_mesh_bvh)  # here, not at the first render
        check_block_dim(render_block_dim)
        check_mesh_bvh_leaf_size(render_mesh_bvh_leaf_size)
        self.render_mesh_bvh, self.render_block_dim = render_mesh_bvh, render_block_dim
        self.render_mesh_bvh_leaf_size = render_mesh_bvh_leaf_size
        self.image_size, self.cameras, self.protocol_flip = int(image_size), tuple(cameras), bool(protocol_flip)
        self._renderer = None  # CameraRenderer, created on first render (builds warp BVHs and textures)
        self.meta = scene.meta
        self.num_worlds = int(num_worlds)
        # the scene's MjModel, or a copy with the solver preset / overrides (see solver_model)
        self.mj_model, self.solver = solver_model(scene.mj_model, solver, solver_iterations=solver_iterations,
                                                  ls_iterations=ls_iterations, tolerance=tolerance,
                                                  jacobian=jacobian, sleep=sleep, ccd_iterations=ccd_iterations)
        self.mx = without_render_only_fields(mjx.put_model(self.mj_model, impl="warp"))
        # MJX-warp's own reading of "auto" (sparse above 32 dofs; C MuJoCo's threshold is 60)
        self.solver["sparse"] = bool(self.mx._impl.is_sparse)
        self.substeps = int(self.meta["substeps"])
        self.robot = controller.indices_from_meta(self.meta, scene.mj_model)
        self.osc_params = osc.params_from_meta(self.meta["osc"])
        self.goal = self.meta["goal"]
        # (V * N, 1 + nq + nv): row v * N + i is initial state i of variant v
        self.init_states = jnp.asarray(np.concatenate([v.init_states for v in self.variants]), jnp.float32)
        self.states_per_variant = int(scene.init_states.shape[0])
        # MJX-warp's fixed buffers: constraint rows per world (njmax) and one contact buffer for all
        # worlds (naconmax); `buffer_overflow` / `check_buffers` tell when a rollout outgrew them
        self.contacts_per_world, self.constraints_per_world = int(contacts_per_world), int(constraints_per_world)
        if min(self.contacts_per_world, self.constraints_per_world) < 1:
            raise ValueError(f"contacts_per_world and constraints_per_world must be >= 1, got "
                             f"{contacts_per_world} and {constraints_per_world}")
        if substep not in SUBSTEP_MODES:
            raise ValueError(f"substep must be one of {SUBSTEP_MODES}, got {substep!r}")
        if substep == "split":
            reason = split_step.unavailable_reason() or split_step.unsupported_reason(self.mj_model)
            if reason:
                warnings.warn(f"{reason}; Env falls back to substep='forward_step' (mjx.step + mjx.forward)",
                              stacklevel=2)
                substep = "forward_step"
        self.substep_mode = substep  # the one in use
        snap = self.meta["osc"]["reset_arm_state"]
        self._reset_arm = {k: jnp.asarray(v, jnp.float32) for k, v in snap.items()}

    @property
    def num_init_states(self) -> int:
        """Rows of the initial-state table: states_per_variant for each of the variants."""
        return int(self.init_states.shape[0])

    def init_index(self, variant: int, index: int) -> int:
        """The reset index of packaged initial state `index` of variant (task) `variant`."""
        return int(variant) * self.states_per_variant + int(index)

    def _model(self, model_fields: dict):
        """The mjx.Model of a world: the shared one, or with its variant's fields (vmapped: per world)."""
        return self.mx.replace(**model_fields) if model_fields else self.mx

    # ------------------------------------------------------------------ reset

    def reset(self, index_or_key) -> State:
        """State at a packaged initial state: an int index, or a PRNG key choosing one uniformly.

        Vmappable over the argument; for more than one world, build the env with num_worlds.
        """
        index_or_key = jnp.asarray(index_or_key) if not isinstance(index_or_key, jax.Array) else index_or_key
        if jnp.issubdtype(index_or_key.dtype, jax.dtypes.prng_key) or index_or_key.shape == (2,):
            index = jax.random.randint(index_or_key, (), 0, self.num_init_states)
        elif index_or_key.shape == () and jnp.issubdtype(index_or_key.dtype, jnp.integer):
            index = index_or_key
        else:
            raise ValueError(f"reset takes an init-state index or a PRNG key, got shape {index_or_key.shape} "
                             f"dtype {index_or_key.dtype}")
        flat = self.init_states[jnp.clip(index, 0, self.num_init_states - 1)]
        nq = self.mj_model.nq
        data = mjx.make_data(self.mj_model, impl="warp", naconmax=self.contacts_per_world * self.num_worlds,
                             njmax=self.constraints_per_world)
        data = data.replace(time=flat[0], qpos=flat[1:1 + nq], qvel=flat[1 + nq:])
        variant = (jnp.clip(index, 0, self.num_init_states - 1) // self.states_per_variant).astype(jnp.int32)
        if self._variant_geom_poses is not None:
            geom_xpos, geom_xmat = self._variant_geom_poses
            data = data.replace(geom_xpos=geom_xpos[variant], geom_xmat=geom_xmat[variant])
        model_fields = {name: table[variant] for name, table in self._variant_fields.items()}
        data = mjx.forward(self._model(model_fields), data)
        return State(data=data, goal_ori=jnp.asarray(self.meta["osc"]["initial_goal_ori"], jnp.float32),
                     finger_action=jnp.zeros(2, jnp.float32), step=jnp.zeros((), jnp.int32),
                     bad_action=jnp.zeros((), bool), stale_controller=jnp.ones((), bool), variant=variant,
                     model_fields=model_fields)

    # ------------------------------------------------------------------ step

    def step(self, state: State, action: jnp.ndarray) -> State:
        """One 20 Hz control step with LIBERO's 7-D action (see ACTION_DIM). One world; vmappable.

        A non-finite action is not simulated: it is replaced by zeros and latches
        state.bad_action, which `check_actions` (and the Env rollout helpers) turn into an error.
        """
        action = jnp.asarray(action)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},) per world (dx, dy, dz, ax, ay, az, gripper), "
                             f"got {action.shape}; for a batch, vmap step over the leading axis")
        finite = jnp.all(jnp.isfinite(action))
        action = jnp.where(finite, action, 0.0).astype(jnp.float32)
        arm_action, grip_command = action[:6], action[6:]
        d0 = state.data
        mx = self._model(state.model_fields)
        # robosuite's first step after set_init_state reads the controller's cache of the reset pose
        # (all but the live gravity/Coriolis term); we reproduce that, then read the live state.
        stale = state.stale_controller
        ee_pos = jnp.where(stale, self._reset_arm["ee_pos"], d0.site_xpos[self.robot.eef_site])
        ee_mat = jnp.where(stale, self._reset_arm["ee_mat"], d0.site_xmat[self.robot.eef_site])
        goal_pos, goal_ori = osc.set_goal(self.osc_params, arm_action, ee_pos, ee_mat, state.goal_ori)

        def substep(carry, first):
            d, fingers = carry
            fingers = controller.gripper_ramp(fingers, grip_command, self.robot.gripper_speed)
            live = controller.arm_state(mx, d, self.robot)
            cached = live._replace(**self._reset_arm)
            arm = jax.tree.map(lambda c, x: jnp.where(stale & first, c, x), cached, live)
            ctrl = controller.actuator_command(arm, self.robot, self.osc_params, goal_pos, goal_ori,
                                               fingers, self.mj_model.nu)
            d = d.replace(ctrl=ctrl)
            if self.substep_mode == "split":  # d holds step1 at the current state (reset: forward)
                d = split_step.step1(mx, split_step.step2(mx, d))
            else:
                d = mjx.forward(mx, mjx.step(mx, d))
            return (d, fingers), None

        firsts = jnp.arange(self.substeps) == 0
        (data, fingers), _ = jax.lax.scan(substep, (d0, state.finger_action), firsts)
        return State(data=data, goal_ori=goal_ori, finger_action=fingers, step=state.step + 1,
                     bad_action=state.bad_action | ~finite, stale_controller=jnp.zeros((), bool),
                     variant=state.variant, model_fields=state.model_fields)

    # ------------------------------------------------------------------ read-outs

    def observe(self, state: State) -> dict:
        """Proprioception of one world (vmappable): LIBERO's robot0_* observations.

        eef_pos (3,), eef_axis_angle (3,), gripper_qpos (2,), proprio (8,) = their concatenation
        (the policies' state input), joint_pos (7,), joint_vel (7,).
        """
        d, r = state.data, self.robot
        eef_pos = d.site_xpos[r.eef_site]
        axis_angle = _axis_angle_from_wxyz(d.xquat[r.eef_body])
        gripper_qpos = d.qpos[r.gripper_qpos]
        return {"eef_pos": eef_pos, "eef_axis_angle": axis_angle, "gripper_qpos": gripper_qpos,
                "proprio": jnp.concatenate([eef_pos, axis_angle, gripper_qpos]),
                "joint_pos": d.qpos[r.arm_qpos], "joint_vel": d.qvel[r.arm_dof]}

    def renderer(self, pending=None):
        """The env's `render.CameraRenderer` (num_worlds, image_size, cameras), created on first use.

        pending: a pytree (a State) whose computation may still be running; it is waited for before the
        renderer is built, since that computation's MJX-warp callbacks may parse warp kernels on an XLA
        thread while the build parses its own (a CPython 3.11 race: `render._prebuild_render_kernel`)."""
        if self._renderer is None:
            from svla_jax.sim.render import CameraRenderer

            jax.block_until_ready(pending)  # a no-op on tracers (render under jit)
            # `env = make_env(...)` again: the old env was still referenced while this one was built
            release_dropped_envs()
            self._renderer = CameraRenderer(self.mj_model, self.mx, self.num_worlds, self.image_size,
                                            self.cameras, self.protocol_flip, cache_static=self.render_cache,
                                            mesh_bvh=self.render_mesh_bvh, block_dim=self.render_block_dim,
                                            mesh_bvh_leaf_size=self.render_mesh_bvh_leaf_size)
        return self._renderer

    def render(self, state: State) -> jnp.ndarray:
        """uint8 [num_worlds, len(cameras), image_size, image_size, 3]: the cameras' images (default
        agentview, robot0_eye_in_hand) flipped 180 degrees as LIBERO's evaluation gives them to the
        policy. Takes the whole batch (leading axis num_worlds), outside vmap; jittable, so it can sit
        in a lax.scan body after `vmap(env.step)`. With num_worlds == 1 a single unbatched state gives
        [len(cameras), image_size, image_size, 3].
        """
        return self.renderer(pending=state).render(state.data)

    def success(self, state: State) -> jnp.ndarray:
        """(batch...) bool: the world's task's BDDL goal holds. Call on the whole batch, outside vmap."""
        if len(self.variants) == 1:
            return bddl_goal.goal_satisfied(self.goal, state.data, self.mj_model.ngeom)
        each = jnp.stack([bddl_goal.goal_satisfied(v.meta["goal"], state.data, self.mj_model.ngeom)
                          for v in self.variants], -1)  # (batch..., V): every task's goal, every world
        return jnp.take_along_axis(each, state.variant[..., None], -1)[..., 0]

    def goal_clauses(self, state: State) -> jnp.ndarray:
        """(batch..., n_clauses) bool: each conjunct of the goal. Outside vmap, like `success`."""
        if len(self.variants) > 1:
            raise ValueError("goal_clauses is per task: an Env over several variants has one goal per world; "
                             "use success(), or an Env of one task")
        return bddl_goal.clause_values(self.goal, state.data, self.mj_model.ngeom)

    def buffer_overflow(self, state: State) -> jnp.ndarray:
        """(batch...) bool: the world dropped constraint rows or contacts since its reset (a buffer was full)."""
        return (state.data._impl.overflow & sum(BUFFER_OVERFLOW_BITS.values())) != 0

    def check_buffers(self, state: State) -> None:
        """Raise ValueError if any world of `state` overflowed its constraint or contact buffer since
        reset: the rows or contacts past it were dropped, so its physics is wrong from then."""
        overflow = np.asarray(state.data._impl.overflow).reshape(-1)
        sizes = {"constraints_per_world": self.constraints_per_world, "contacts_per_world": self.contacts_per_world}
        full = [(name, np.flatnonzero(overflow & bits).tolist()) for name, bits in BUFFER_OVERFLOW_BITS.items()]
        full = [(name, worlds) for name, worlds in full if worlds]
        if full:
            raise ValueError("; ".join(f"world(s) {worlds[:16]} overflowed the buffer of {name}={sizes[name]}"
                                       for name, worlds in full)
                             + ". What did not fit was dropped, so those worlds' physics is wrong: build the Env "
                             "with more, e.g. " + ", ".join(f"{name}={2 * sizes[name]}" for name, _ in full) + ".")

    def object_positions(self, state: State) -> dict:
        """{object name: (batch..., 3) body position} for the task's objects and fixtures."""
        return {name: state.data.xpos[..., i, :] for name, i in self.meta["object_body_ids"].items()}


def check_actions(state: State) -> None:
    """Raise ValueError if any world of `state` was stepped with a non-finite action."""
    bad = np.asarray(state.bad_action)
    if bad.any():
        worlds = np.flatnonzero(bad.reshape(-1)).tolist()
        raise ValueError(f"non-finite action (NaN or inf) given to world(s) {worlds[:16]}; "
                         "those steps were not simulated. Check the policy output before env.step.")
