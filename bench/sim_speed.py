"""Control steps per second of the MJX LIBERO env with camera rendering, at several world counts.

    python -m bench.sim_speed --scene-dir ~/.cache/svla_jax/sim/spatial/00 --worlds 64,512,2048 \
        --image-size 128 --steps 10 --out speed.json

Each measurement: `jit(lax.scan)` over T control steps of `vmap(env.step)` followed by
`env.render` (2 cameras), random actions in [-1, 1]; the first call compiles, the second is timed.
env-steps/s = worlds * T / seconds. Results are appended to --out (JSON) as each one finishes.
`--groups 1,2 --streams off,on` also splits the worlds into envs of num_worlds / groups each, stepped one
after another or (streams on) each on a GPU stream of its own (bench/gpu_streams.py; no faster on an
H100 or H200, docs/BENCHMARKS.md).
`--physics-only` adds the same rollout without rendering after the rendered ones; `--no-render`
measures only that. `--render-cache on,off` measures the rendered rollouts with and without the
static background cache of world-fixed cameras (svla_jax/sim/render.py; on by default).
`--mesh-bvh default,sah`, `--render-block-dim 32,64` and `--mesh-bvh-leaf-size 0,4` time the renderer's mesh
BVH builder (mujoco_warp's cuBQL against Warp's host SAH), the render megakernel's threads per block (default
render.RENDER_BLOCK_DIM, 32; 0: mujoco_warp's 64) and the triangles per mesh BVH leaf (default
render.RENDER_MESH_BVH_LEAF_SIZE, 1; 0: mujoco_warp's 2),
every combination; none of them changes an image.
`--substep split|forward_step` picks Env's physics substep (default split:
step1 -> ctrl -> step2; forward_step: ctrl -> mjx.step -> mjx.forward); a comma list, e.g.
`--substep split,forward_step`, measures each world count in each mode back to back.

    python -m bench.sim_speed --worlds 8,32 --steps 2 --no-render --substep split,forward_step

Solver: `--solver default|fast|safe` (Env's SOLVER_PRESETS; default = the scene's own opt: Newton,
100 iterations, ls_iterations 50, tolerance 1e-8; fast = 10 iterations, safe = 20) and
`--iterations`, `--ls-iterations`, `--tolerance` overriding the preset; all four take comma lists,
and every combination is measured for each world count and substep mode. Each result records the
settings in use (`solver`, `constraint_buffer_per_world`) and MJX-warp's solver iteration count in
the last substep of every control step (`solver_niter_max` / `_mean` over worlds and steps,
`solver_niter_at_cap`: the share at the cap); random actions drive it harder than
bench/sim_fidelity's scripted motion. The GPU run of the presets (docs/SIM.md, "Solver settings"):

    python -m bench.sim_speed --worlds 2048 --image-size 128 --steps 10 --physics-only --solver default,fast,safe

`--settle-steps 10` first runs eval.main's 10 wait steps of LIBERO's no-op, untimed, so that the timed
rollout starts where a policy's first action does: the objects at rest (asleep, with `--sleep on`).

`--constraints-per-world 1024,512` times the constraint-row buffer (MJX-warp's njmax): many solver
kernels launch one thread per (world, row) of it, used or not.

On CPU, physics only, as in docs/SIM.md's solver sweep:

    python -m bench.sim_speed --worlds 32 --steps 6 \
        --no-render --iterations 100,20,10,5,2
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

from bench import gpu_streams
from bench.render_speed import RenderSetting, add_render_setting_args, render_setting_grid
from bench.solver_sweep import add_solver_args, comma_list, solver_grid
from svla_jax.sim import cpu_flags  # imports jax but starts no backend

cpu_flags.apply()  # MJX on the CPU (a CPU-only flag, so harmless on a GPU), before JAX starts a backend


def settle(env, states, steps: int):
    """`steps` control steps of LIBERO's no-op (svla_jax/evaluation/rollout.py's WAIT_ACTION, gripper open) from `states`
    (a batch of env.State): what eval.main runs before the policy acts, so that the objects come to rest."""
    import jax
    import jax.numpy as jnp

    from svla_jax.evaluation.rollout import WAIT_ACTION

    if steps < 0:
        raise ValueError(f"settle steps must be >= 0, got {steps}")
    action = jnp.broadcast_to(jnp.asarray(WAIT_ACTION, jnp.float32), (env.num_worlds, len(WAIT_ACTION)))
    step = jax.vmap(env.step)
    return jax.jit(lambda s: jax.lax.scan(lambda c, _: (step(c, action), None), s, None, length=steps)[0])(states)


def measure(scene, num_worlds: int, image_size: int, steps: int, render: bool, substep: str = "split",
            solver: dict | None = None, profile: str | None = None, render_cache: bool = True,
            groups: int = 1, streams: bool = False, hlo_out: str | None = None, settle_steps: int = 0,
            render_setting: RenderSetting = RenderSetting()) -> dict:
    """One timed rollout (after a compiling one); profile: a directory for a jax.profiler trace of a
    third rollout (warp's kernels show by name: python -m bench.profile_summary DIR --calls 1).

    groups > 1: the worlds split into that many envs of num_worlds / groups, each stepped and rendered in
    turn within a control step; streams: each group's step and render on a GPU stream of its own
    (bench/gpu_streams.py), so that one group's kernels could run beside another's. hlo_out: the rollout's
    optimised HLO is written there (the order of the streams' async starts and dones)."""
    import jax
    import jax.numpy as jnp

    from svla_jax.sim.env import ACTION_DIM, Env

    if num_worlds % groups:
        raise ValueError(f"--groups {groups} does not divide {num_worlds} worlds")
    per_group = num_worlds // groups
    t0 = time.perf_counter()
    envs = [Env(scene, num_worlds=per_group, image_size=image_size, substep=substep, render_cache=render_cache,
                render_mesh_bvh=render_setting.mesh_bvh, render_block_dim=render_setting.block_dim,
                render_mesh_bvh_leaf_size=render_setting.mesh_bvh_leaf_size, **(solver or {}))
            for _ in range(groups)]
    env = envs[0]
    renderers = [e.renderer() for e in envs] if render else []  # each group's, built before the trace
    cached = renderers[0].cached_cameras if render else ()
    build_s = time.perf_counter() - t0
    states = tuple(jax.jit(jax.vmap(e.reset))(jnp.arange(g * per_group, (g + 1) * per_group) % e.num_init_states)
                   for g, e in enumerate(envs))
    settle_s = 0.0
    if settle_steps:  # the protocol's wait steps, untimed: the timed rollout starts from objects at rest
        t0 = time.perf_counter()
        states = jax.block_until_ready(tuple(settle(e, s, settle_steps) for e, s in zip(envs, states)))
        settle_s = time.perf_counter() - t0
    actions = jax.random.uniform(jax.random.PRNGKey(0), (steps, groups, per_group, ACTION_DIM), minval=-1.0,
                                 maxval=1.0)

    def group_step(e):
        def step(state, action):
            state = jax.vmap(e.step)(state, action)
            checksum = e.render(state)[:, :, ::16, ::16].astype(jnp.float32).mean() if render else jnp.float32(0)
            return state, checksum
        return jax.jit(step)

    steppers = [group_step(e) for e in envs]
    if streams:
        steppers = [gpu_streams.on_stream(g + 1, f) for g, f in enumerate(steppers)]

    def body(states, action):
        out = [f(s, a) for f, s, a in zip(steppers, states, action)]
        states = tuple(o[0] for o in out)
        data = [s.data._impl for s in states]
        rows = jnp.concatenate([d.nefc for d in data])  # constraint rows per world, last substep of the step
        # contact / constraint buffer use (MJX-warp: one contact buffer shared by a group's worlds)
        return states, (jnp.max(jnp.stack([jnp.max(d.nacon) for d in data])),
                        jnp.max(rows),
                        jnp.mean(jnp.stack([o[1] for o in out])),
                        jnp.concatenate([d.solver_niter for d in data]),
                        # mean rows over worlds, and the share of body trees awake (sleep on: the rest are frozen)
                        jnp.mean(rows.astype(jnp.float32)),
                        jnp.mean(jnp.concatenate([d.tree_awake for d in data]).astype(jnp.float32)))

    t0 = time.perf_counter()
    rollout = jax.jit(lambda s, a: jax.lax.scan(body, s, a)).lower(states, actions).compile()
    if hlo_out:
        pathlib.Path(hlo_out).write_text(rollout.as_text())
    jax.block_until_ready(rollout(states, actions))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    final, (contacts, constraints, checksums, niter, mean_rows, awake) = jax.block_until_ready(rollout(states, actions))
    seconds = time.perf_counter() - t0
    if profile:
        with jax.profiler.trace(profile):
            jax.block_until_ready(rollout(states, actions))
    overflow = sum(int(jnp.sum(e.buffer_overflow(f))) for e, f in zip(envs, final))
    qpos = jnp.concatenate([f.data.qpos for f in final])
    return {"worlds": num_worlds, "groups": groups, "streams": bool(streams), "render": render,
            "substep": env.substep_mode, "solver": env.solver,
            "solver_niter_max": int(niter.max()), "solver_niter_mean": float(niter.mean()),
            "solver_niter_at_cap": float((niter >= env.solver["iterations"]).mean()),
            "cameras": list(env.cameras) if render else [], "render_cache": render_cache if render else None,
            "render_mesh_bvh": (render_setting.mesh_bvh or "mujoco_warp's") if render else None,
            "render_block_dim": renderers[0].block_dim if render else None,
            "render_mesh_bvh_leaf_size": (render_setting.mesh_bvh_leaf_size or "mujoco_warp's") if render else None,
            "static_cached_cameras": list(cached),
            "image_size": image_size if render else None,
            "steps": steps, "settle_steps": settle_steps, "settle_s": settle_s, "seconds": seconds,
            "env_steps_per_s": num_worlds * steps / seconds, "ms_per_control_step": 1e3 * seconds / steps,
            "first_call_s": compile_s, "build_s": build_s, "device": str(jax.devices()[0]),
            "peak_contacts_per_world": float(contacts.max()) / per_group, "contact_buffer_per_world":
            env.contacts_per_world, "peak_constraints_per_world": int(constraints.max()),
            "constraint_buffer_per_world": env.constraints_per_world,
            "mean_constraints_per_world_by_step": [round(float(v), 1) for v in mean_rows],
            "awake_tree_share_by_step": [round(float(v), 3) for v in awake],
            # worlds whose constraint or contact buffer overflowed at any substep (MJX-warp latches it; the
            # peaks above are sampled at the last substep of each control step only)
            "buffer_overflow_worlds": overflow,
            "image_checksum": float(jnp.mean(checksums)),
            "image_checksum_finite": bool(jnp.all(jnp.isfinite(checksums))),
            # the end state, to compare settings that should simulate the same worlds (groups, streams)
            "final_qpos_sum": float(jnp.sum(qpos)),
            "qpos_finite": bool(jnp.all(jnp.isfinite(qpos)))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene-dir", help="a scene cache entry (model.mjb or model.mjb.xz, init_states.npy, meta.json)")
    p.add_argument("--suite", default="spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--worlds", default="64,512,2048")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--settle-steps", type=int, default=0,
                   help="control steps of LIBERO's no-op before the timed rollouts, untimed (eval.main's "
                        "wait steps: 10), so that they start with the objects at rest (island sleeping has "
                        "them asleep by then)")
    p.add_argument("--physics-only", action="store_true", help="also measure without rendering")
    p.add_argument("--no-render", action="store_true", help="measure only without rendering")
    p.add_argument("--substep", default="split", help="split, forward_step, or a comma list of them")
    p.add_argument("--render-cache", default="on", help="on, off, or on,off: render.CameraRenderer's cache_static")
    add_render_setting_args(p)
    p.add_argument("--constraints-per-world", type=comma_list(int), default=[1024],
                   help="Env's constraint-row buffer per world (MJX-warp's njmax), comma list; rows past it "
                        "are dropped: buffer_overflow_worlds counts the worlds that lost some (the "
                        "peak_constraints_per_world sample, taken at the last substep of each control step, "
                        "can miss them)")
    p.add_argument("--groups", type=comma_list(int), default=[1],
                   help="split the worlds into this many envs, stepped in turn (comma list, e.g. 1,2)")
    p.add_argument("--streams", default="off",
                   help="off, on, or off,on: with groups > 1, each group on a GPU stream of its own "
                        "(bench/gpu_streams.py)")
    p.add_argument("--hlo-dir", help="write each rendered rollout's optimised HLO there")
    add_solver_args(p)
    p.add_argument("--profile", help="a jax.profiler trace of the first measurement's rollout under DIR")
    p.add_argument("--profile-all", action="store_true",
                   help="with --profile: a trace of every measurement, each under DIR/<label> (e.g. w2048_g2_streams_render)")
    p.add_argument("--out", default="sim_speed.json")
    args = p.parse_args()

    from svla_jax.sim.env import SUBSTEP_MODES
    from svla_jax.sim.scene import load_scene, load_scene_dir

    if args.settle_steps < 0:
        p.error(f"--settle-steps must be >= 0, got {args.settle_steps}")
    render_variants = render_setting_grid(p, args)
    scene = load_scene_dir(os.path.expanduser(args.scene_dir)) if args.scene_dir else load_scene(args.suite, args.task)
    results = []
    modes = args.substep.split(",")
    if not set(modes) <= set(SUBSTEP_MODES):
        p.error(f"--substep: each of {args.substep!r} must be one of {SUBSTEP_MODES}")
    solvers = [dict(s, constraints_per_world=n) for s in solver_grid(p, args) for n in args.constraints_per_world]
    caches = args.render_cache.split(",")
    if not set(caches) <= {"on", "off"}:
        p.error(f"--render-cache: each of {args.render_cache!r} must be on or off")
    # (cache, RenderSetting) of each rendered rollout
    render_settings = [(c == "on", setting) for c in caches for setting in render_variants]
    worlds = [int(w) for w in args.worlds.split(",")]
    stream_modes = args.streams.split(",")
    if not set(stream_modes) <= {"on", "off"}:
        p.error(f"--streams: each of {args.streams!r} must be on or off")
    bad = [(w, g) for w in worlds for g in args.groups if g < 1 or w % g]
    if bad:
        p.error(f"--groups must divide every world count: {bad}")
    # (groups, streams): one group has no other stream to run beside
    splits = list(dict.fromkeys((g, g > 1 and s == "on") for g in args.groups for s in stream_modes))
    # rendered rollouts (each world count with every cache setting back to back), then physics only
    plan = [] if args.no_render else [(w, True, rs, mode, solver, split) for w in worlds for rs in render_settings
                                      for mode in modes for solver in solvers for split in splits]
    if args.physics_only or args.no_render:
        plan += [(w, False, (True, RenderSetting()), mode, solver, split) for w in worlds for mode in modes
                 for solver in solvers for split in splits]
    if args.hlo_dir:
        os.makedirs(args.hlo_dir, exist_ok=True)
    for num_worlds, render, (cache, render_setting), mode, solver, (groups, streams) in plan:
        t0 = time.perf_counter()
        label = f"w{num_worlds}_g{groups}_{'streams' if streams else 'serial'}"
        hlo = os.path.join(args.hlo_dir, f"{label}.hlo") if args.hlo_dir and render else None
        profile = None
        if args.profile and args.profile_all:
            profile = os.path.join(args.profile, f"{label}_{'render' if render else 'physics'}_{len(results)}")
        elif args.profile and not results:
            profile = args.profile
        try:
            r = measure(scene, num_worlds, args.image_size, args.steps, render, mode, solver,
                        profile, render_cache=cache, groups=groups,
                        streams=streams, hlo_out=hlo, settle_steps=args.settle_steps, render_setting=render_setting)
        except Exception as e:  # record and go on: a larger batch may not fit
            r = {"worlds": num_worlds, "groups": groups, "streams": streams, "render": render,
                 "render_cache": cache, "render_mesh_bvh": render_setting.mesh_bvh,
                 "render_block_dim": render_setting.block_dim,
                 "render_mesh_bvh_leaf_size": render_setting.mesh_bvh_leaf_size,
                 "substep": mode, "solver_kwargs": solver,
                 "error": f"{type(e).__name__}: {e}"[:2000]}
        r["wall_s"] = time.perf_counter() - t0
        results.append(r)
        pathlib.Path(args.out).write_text(json.dumps({"task": scene.meta["task_name"], "results": results}, indent=1))
        print(json.dumps(r), flush=True)
        if r.get("buffer_overflow_worlds"):  # that rollout's physics dropped rows or contacts: not a valid figure
            print(f"warning: {r['buffer_overflow_worlds']} of {num_worlds} worlds overflowed their constraint or "
                  f"contact buffer ({solver}); raise --constraints-per-world", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
