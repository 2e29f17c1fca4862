"""Render time of the LIBERO cameras with and without the static background cache, and whether the images agree.

    python -m bench.render_speed --suites spatial,object,goal,10 --worlds 4 --image-size 128 --out render.json
    python -m bench.render_speed --scene-dir /root/scene/00 --worlds 2048 --image-size 128    # a GPU, one scene

Per scene: `num_worlds` worlds from the packaged initial states, moved by `--steps` control steps of
random actions (so the arm and the objects are off their initial poses), then `jit(env.render)` of the
batch with `render.CameraRenderer(cache_static=True)` (agentview's static geoms traced once; the
default) and with `cache_static=False` (every geom traced at every call). The two are timed in
alternation, `--rounds` times each, `--repeats` synchronised calls per round; each result records the
median call time of each, the speed-up, and the number of pixels in which the two images differ
(0 expected: the cache is exact).

`--mesh-bvh default,sah --render-block-dim 32,64,128 --mesh-bvh-leaf-size 0,4` adds cached renderers with those
render settings (the mesh BVH builder, the megakernel's threads per block and the triangles per mesh BVH leaf,
render.CameraRenderer's mesh_bvh / block_dim / mesh_bvh_leaf_size; default and 0 are mujoco_warp's cuBQL, 64
and 2), every combination other than the renderer's defaults (cuBQL, render.RENDER_BLOCK_DIM = 32,
render.RENDER_MESH_BVH_LEAF_SIZE = 1 per leaf), timed in the same alternation; `variants` records each one's
median and its pixels that differ from the default cached renderer's (0 expected: no setting changes which surface a ray hits).

    python -m bench.render_speed --scene-dir /root/scene/00 --worlds 2048 --mesh-bvh default,sah --render-block-dim 32,128
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import time
from typing import NamedTuple

from bench.solver_sweep import comma_list
from svla_jax.sim import cpu_flags  # imports jax but starts no backend

cpu_flags.apply()  # MJX on the CPU, before JAX starts a backend

from svla_jax.sim.render import RENDER_BLOCK_DIM, RENDER_MESH_BVH_LEAF_SIZE  # noqa: E402  (after the CPU flags)


class RenderSetting(NamedTuple):
    """render.CameraRenderer's speed settings, its defaults by default; None: mujoco_warp's (cuBQL, 64 threads per
    block, 2 per leaf)."""
    mesh_bvh: str | None = None
    block_dim: int | None = RENDER_BLOCK_DIM
    mesh_bvh_leaf_size: int | None = RENDER_MESH_BVH_LEAF_SIZE

    def name(self) -> str:
        return (f"cached_{self.mesh_bvh or 'default'}_bd{self.block_dim or 64}"
                + (f"_leaf{self.mesh_bvh_leaf_size}" if self.mesh_bvh_leaf_size else ""))


def add_render_setting_args(parser: argparse.ArgumentParser) -> None:
    """--mesh-bvh, --render-block-dim and --mesh-bvh-leaf-size (render.CameraRenderer's mesh_bvh / block_dim /
    mesh_bvh_leaf_size), comma lists."""
    parser.add_argument("--mesh-bvh", type=comma_list(str), default=["default"],
                        help="comma list of render.MESH_BVH_CONSTRUCTORS and default (mujoco_warp's, cuBQL): the "
                             "renderer's mesh BVH builder, e.g. default,sah")
    parser.add_argument("--render-block-dim", type=comma_list(int), default=[RENDER_BLOCK_DIM],
                        help=f"comma list of the render megakernel's threads per block (default {RENDER_BLOCK_DIM}, "
                             f"render.RENDER_BLOCK_DIM; 0: mujoco_warp's, 64), e.g. 32,64,128")
    parser.add_argument("--mesh-bvh-leaf-size", type=comma_list(int), default=[RENDER_MESH_BVH_LEAF_SIZE],
                        help=f"comma list of triangles per mesh BVH leaf (default {RENDER_MESH_BVH_LEAF_SIZE}, "
                             f"render.RENDER_MESH_BVH_LEAF_SIZE; 0: mujoco_warp's, 2), e.g. 0,1,4")


def render_setting_grid(parser: argparse.ArgumentParser, args) -> list[RenderSetting]:
    """Every combination of --mesh-bvh, --render-block-dim and --mesh-bvh-leaf-size, None for mujoco_warp's
    (default / 0); a bad value is the parser's error, before any scene loads."""
    from svla_jax.sim.render import check_block_dim, check_mesh_bvh, check_mesh_bvh_leaf_size

    grid = [RenderSetting(None if b == "default" else b, d or None, leaf or None)
            for b in args.mesh_bvh for d in args.render_block_dim for leaf in args.mesh_bvh_leaf_size]
    try:
        for setting in grid:
            check_mesh_bvh(setting.mesh_bvh)
            check_block_dim(setting.block_dim)
            check_mesh_bvh_leaf_size(setting.mesh_bvh_leaf_size)
    except ValueError as e:
        parser.error(f"--mesh-bvh / --render-block-dim / --mesh-bvh-leaf-size: {e} (default / 0: mujoco_warp's)")
    return grid


def measure(scene, num_worlds: int, image_size: int, steps: int, rounds: int, repeats: int,
            variants: tuple = ()) -> dict:
    """variants: RenderSettings of further cached renderers."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from svla_jax.sim.env import ACTION_DIM, Env
    from svla_jax.sim.render import CameraRenderer

    env = Env(scene, num_worlds=num_worlds, image_size=image_size)
    states = jax.jit(jax.vmap(env.reset))(jnp.arange(num_worlds) % env.num_init_states)
    actions = jax.random.uniform(jax.random.PRNGKey(0), (num_worlds, ACTION_DIM), minval=-1.0, maxval=1.0)
    step = jax.jit(jax.vmap(env.step))
    for _ in range(steps):
        states = step(states, actions)
    renderers = {"cached": env.renderer(),
                 "full": CameraRenderer(env.mj_model, env.mx, num_worlds, image_size, env.cameras, cache_static=False)}
    for setting in variants:
        if setting != RenderSetting():
            renderers[setting.name()] = CameraRenderer(env.mj_model, env.mx, num_worlds, image_size, env.cameras,
                                                       **setting._asdict())
    calls = {name: jax.jit(r.render) for name, r in renderers.items()}
    images = {name: np.asarray(call(states.data)) for name, call in calls.items()}  # compiles
    times = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(call(states.data))
                times[name].append(time.perf_counter() - t0)
    median = {name: float(np.median(t)) for name, t in times.items()}
    differ = np.any(images["cached"] != images["full"], axis=-1)  # (worlds, cameras, H, W)
    return {"task": scene.meta["task_name"], "worlds": num_worlds, "image_size": image_size,
            "cameras": list(env.cameras), "static_cached_cameras": list(renderers["cached"].cached_cameras),
            "cache_blocker": renderers["cached"].cache_blocker,
            "ms_cached": 1e3 * median["cached"], "ms_full": 1e3 * median["full"],
            "speedup": median["full"] / median["cached"], "calls_each": rounds * repeats,
            "variants": {name: {"ms": 1e3 * median[name], "speedup_vs_cached": median["cached"] / median[name],
                                "differing_pixels_vs_cached": int(np.any(images[name] != images["cached"], -1).sum())}
                         for name in renderers if name.startswith("cached_")},
            "differing_pixels_per_camera": differ.sum(axis=(0, 2, 3)).tolist(),
            "pixels_per_camera": num_worlds * image_size * image_size,
            "device": str(jax.devices()[0])}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene-dir", help="one scene cache entry (model.mjb or model.mjb.xz, init_states.npy, meta.json)")
    p.add_argument("--suites", default="spatial", help="comma list of suites (task --task of each)")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--steps", type=int, default=3, help="random control steps before rendering")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    add_render_setting_args(p)
    p.add_argument("--out", default="render_speed.json")
    args = p.parse_args()
    variants = render_setting_grid(p, args)

    from svla_jax.sim.scene import load_scene, load_scene_dir

    scenes = ([load_scene_dir(os.path.expanduser(args.scene_dir))] if args.scene_dir else
              [load_scene(suite, args.task) for suite in args.suites.split(",")])
    results = []
    for scene in scenes:
        r = measure(scene, args.worlds, args.image_size, args.steps, args.rounds, args.repeats, tuple(variants))
        results.append(r)
        pathlib.Path(args.out).write_text(json.dumps({"results": results}, indent=1))
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
