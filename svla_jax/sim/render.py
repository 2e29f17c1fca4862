"""Camera images of a batch of worlds from MJX-warp's batch ray-tracing renderer, as LIBERO's policy sees them.

LIBERO's evaluation reads robosuite's `agentview_image` / `robot0_eye_in_hand_image` observations
(OpenGL row order: bottom row first) and flips them 180 degrees (`img[::-1, ::-1]`) before the policy.
MJX-warp renders top row first, so robosuite's observation is `upright[::-1]` and the policy image is
`upright[::-1][::-1, ::-1]`. `CameraRenderer.render` returns exactly that (or robosuite's raw
observation with `protocol_flip=False`).

Scene content follows robosuite's offscreen renderer: geom groups 1 and 2 (visual meshes; the
group-0 collision geoms are hidden, as robosuite's `vopt.geomgroup[0] = 0` hides them), textures on.

Static background cache (`cache_static=True`, the default): a camera fixed to the world (LIBERO's
agentview) sees the static part of the scene (floor, walls, table, the robot's pedestal and base: every
geom whose body is welded to the world) the same way at every step, since without shadows a pixel's
colour depends only on the one surface its ray hits, the lights and the camera, all fixed. So the
static geoms are ray-traced once, for one world, with their depth, and each step traces only the moving
geoms (robot, objects) for fixed cameras, keeping per pixel whichever hit is nearer. That is the
closest hit over all geoms, as a full trace finds it, so the images are the same (tests/test_sim_render.py
compares them). Moving cameras (the wrist camera) are traced in full every step. The cache is
skipped, with a full trace of every camera, where it would not be exact: shadows on, a light that
moves, mocap bodies, or flex objects.

The warp render context fixes the number of worlds when it is created, so `render` takes the whole
batch of `mjx.Data` (leading axis = num_worlds) and must not be vmapped; inside a jitted
`lax.scan`, call it on the batch after `vmap(env.step)`.
"""
from __future__ import annotations

import contextlib
import copy
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

# robosuite's offscreen render context hides group 0 (collision geoms).
VISUAL_GEOM_GROUPS = (1, 2)
# geom groups of the cache's render-only model copies (MuJoCo has groups 0-5; the scenes use 0-2)
_STATIC_GROUP, _MOVING_GROUP, _HIDDEN_GROUP = 3, 4, 5


def static_bodies(mj_model) -> np.ndarray:
    """(nbody,) bool: the body and all its ancestors have no joints and no mocap, so it never moves."""
    fixed = np.zeros(mj_model.nbody, bool)
    fixed[0] = True  # the world
    for body in range(1, mj_model.nbody):  # MuJoCo orders parents before children
        fixed[body] = (fixed[mj_model.body_parentid[body]] and mj_model.body_jntnum[body] == 0
                       and mj_model.body_mocapid[body] < 0)
    return fixed


def fixed_cameras(mj_model, cameras: Sequence[str]) -> list[str]:
    """The named cameras that never move: mode fixed, on a static body."""
    import mujoco

    fixed = static_bodies(mj_model)
    out = []
    for name in cameras:
        cam = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if mj_model.cam_mode[cam] == mujoco.mjtCamLight.mjCAMLIGHT_FIXED and fixed[mj_model.cam_bodyid[cam]]:
            out.append(name)
    return out


def static_cache_blocker(mj_model, use_shadows: bool) -> str | None:
    """Why the static background cache would not be exact for this scene, or None."""
    import mujoco

    fixed = static_bodies(mj_model)
    moving_lights = [i for i in range(mj_model.nlight) if not fixed[mj_model.light_bodyid[i]]
                     or mj_model.light_mode[i] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED]
    if use_shadows:
        return "shadows are on (a moving geom can shade the static ones)"
    if moving_lights:
        return f"lights {moving_lights} move"
    if mj_model.nmocap or mj_model.nflex:
        return "the scene has mocap bodies or flex objects"
    return None


def _regrouped(mj_model, static_geoms: np.ndarray):
    """A copy of mj_model whose visual geoms sit in _STATIC_GROUP / _MOVING_GROUP, every other geom in
    _HIDDEN_GROUP. Geom groups only select what is drawn; the render context reads them once."""
    visual = np.isin(mj_model.geom_group, VISUAL_GEOM_GROUPS)
    model = copy.copy(mj_model)
    model.geom_group[:] = np.where(visual, np.where(static_geoms, _STATIC_GROUP, _MOVING_GROUP), _HIDDEN_GROUP)
    return model


@contextlib.contextmanager
def _one_build_per_content(module, name: str, content, build=None):
    """Inside, `module.name(mjm, item_id, ...)` returns the object it built earlier for the same item id
    where `content(mjm, item_id)` (a tuple of arrays) is equal, instead of building another.

    The render contexts of one renderer are made from copies of one scene, and what is shared here is only
    read by the render kernels. build: what makes a new object (default: the original `module.name`).
    A module without `name` (another mujoco_warp version) is left alone: each context builds its own."""
    original = getattr(module, name, None)
    if original is None:
        yield
        return
    build = build or original
    made = {}  # item id -> [(content arrays, object)]

    def shared(mjm, item_id, *args, **kwargs):
        arrays = content(mjm, item_id)
        for known, result in made.get(int(item_id), []):
            if all(np.array_equal(a, b) for a, b in zip(known, arrays)):
                return result
        result = build(mjm, item_id, *args, **kwargs)
        made.setdefault(int(item_id), []).append((arrays, result))
        return result

    setattr(module, name, shared)
    try:
        yield
    finally:
        setattr(module, name, original)


@contextlib.contextmanager
def _shared_textures():
    """Render contexts created inside share one Warp copy of each texture whose pixels are equal.

    mujoco_warp's create_render_context converts every texture of the model to a float RGBA Warp texture,
    and a renderer with the static cache creates three contexts of the same scene. Textures are only
    sampled, never written, so the contexts can hold the same objects: two of every three conversions
    and copies saved (LIBERO-Spatial task 0 on the CPU: the renderer built in 7.5 s instead of 13 s,
    with 1.07 GiB less memory). Other mujoco_warp versions, without these private functions, build
    their own as before.
    """
    try:
        from mujoco.mjx.third_party.mujoco_warp._src import render_util
        pixels_of = render_util.texture_pixels
    except (ImportError, AttributeError):
        yield
        return
    with _one_build_per_content(render_util, "create_warp_texture", lambda mjm, tex_id: (pixels_of(mjm, tex_id),)):
        yield


# Mesh BVH builders for the render contexts: Warp's host SAH builder (built once per mesh at construction; all
# of LIBERO-Spatial task 0's 79 meshes in 0.2 s; Warp calls its trees the best for queries, yet on an H200 they
# rendered 4% slower, docs/SIM.md) or the GPU cuBQL builder that mujoco_warp's create_render_context uses, the
# default. The tree does not change which surface a ray hits.
MESH_BVH_CONSTRUCTORS = ("sah", "cubql", "lbvh", "median")


@contextlib.contextmanager
def _mesh_bvhs(wanted: str | None, wanted_leaf_size: int | None = None):
    """Render contexts created inside build their mesh BVHs with the `wanted` constructor and `wanted_leaf_size`
    triangles per leaf (None: mujoco_warp's choices, cuBQL and 2), and share one BVH of each mesh whose vertices
    and faces are equal.

    Meshes are static (the BVH is in the mesh's own frame) and only read by the ray queries, so the three
    contexts of a cached renderer can hold the same wp.Mesh objects. Other mujoco_warp versions, without
    this private function, build their own as before.
    """
    try:
        from mujoco.mjx.third_party.mujoco_warp._src import bvh as warp_bvh
        original = warp_bvh.build_mesh_bvh
    except (ImportError, AttributeError):
        yield
        return

    def build(mjm, meshid, constructor=None, leaf_size=2):  # build_mesh_bvh's signature
        return original(mjm, meshid, constructor=wanted or constructor or "sah",
                        leaf_size=wanted_leaf_size or leaf_size)

    def mesh_arrays(mjm, meshid):  # copies: the slices are views of the model's arrays
        vert, face = mjm.mesh_vertadr[meshid], mjm.mesh_faceadr[meshid]
        return (mjm.mesh_vert[vert:vert + mjm.mesh_vertnum[meshid]].copy(),
                mjm.mesh_face[face:face + mjm.mesh_facenum[meshid]].copy())

    with _one_build_per_content(warp_bvh, "build_mesh_bvh", mesh_arrays, build):
        yield


def check_mesh_bvh(mesh_bvh: str | None) -> None:
    """A ValueError naming the choices unless `mesh_bvh` is one of MESH_BVH_CONSTRUCTORS or None."""
    if mesh_bvh is not None and mesh_bvh not in MESH_BVH_CONSTRUCTORS:
        raise ValueError(f"mesh_bvh must be one of {MESH_BVH_CONSTRUCTORS} or None, got {mesh_bvh!r}")


def check_mesh_bvh_leaf_size(leaf_size: int | None) -> None:
    """A ValueError unless `leaf_size` is None or a whole number of triangles per BVH leaf in [1, 64]."""
    if leaf_size is not None and (int(leaf_size) != leaf_size or not 1 <= leaf_size <= 64):
        raise ValueError(f"mesh BVH leaf size must be a whole number of triangles in [1, 64], got {leaf_size!r}")


# Threads per block of the render megakernel: 32, not mujoco_warp's 64. At 2048 worlds, two 128 px cameras, the
# render alone took 104.5 ms against 108.8 ms and a settled rollout 203.0 against 207.3 ms per control step
# (H200, 2026-12-24, docs/BENCHMARKS.md), with the same pixels; 128 was 9% slower. A launch setting only.
RENDER_BLOCK_DIM = 32

# Triangles per mesh BVH leaf: 1, not mujoco_warp's 2. At 2048 worlds, two 128 px cameras, 32 threads per block, a
# settled rollout took 204.6 against 205.3 ms per control step (10,009 against 9,977 env-steps/s, H100,
# 2026-12-24; two calls of the 2-per-leaf default differed by 0.02%), and the render alone 104.1 against 104.5 ms
# (H200), with the same pixels; 4 per leaf was 8% slower. A BVH build setting only.
RENDER_MESH_BVH_LEAF_SIZE = 1


def check_block_dim(block_dim: int | None) -> None:
    """A ValueError unless `block_dim` is None or a multiple of 32 in [32, 1024] (a CUDA block of whole warps)."""
    if block_dim is not None and (int(block_dim) != block_dim or not 32 <= block_dim <= 1024 or block_dim % 32):
        raise ValueError(f"render block_dim must be a multiple of 32 in [32, 1024], got {block_dim!r}")


def with_render_block_dim(mx, block_dim: int | None):
    """`mx` whose render megakernel launches with `block_dim` threads per block (None: mx unchanged).

    A launch setting only: every pixel is computed the same way. Warp compiles the megakernel once per
    block size."""
    check_block_dim(block_dim)
    if block_dim is None:
        return mx
    import dataclasses

    impl = mx._impl
    return mx.replace(_impl=impl.replace(block_dim=dataclasses.replace(impl.block_dim, render=int(block_dim))))


def _prebuild_render_kernel(warp_context, mj_model) -> None:
    """Build the context's render megakernel now, on the caller's thread.

    mujoco_warp otherwise builds it on the first render. That happens inside XLA's FFI callback, on one
    of XLA's threads, where its ast.parse can race another thread's: CPython 3.11 keeps one AST
    recursion counter per interpreter, and two parses at once fail with "SystemError: AST constructor
    recursion depth mismatch" (CPython gh-106905; seen in CI). `Env.renderer` waits for the state's
    computation first; a parse that still lost the race (a computation dispatched earlier, say) is
    parsed again, which is sound because each parse resets the counter when it starts. The builder
    reads only the light count from the model. Other mujoco_warp versions, without this private
    attribute, are left alone.
    """
    if getattr(warp_context, "_megakernel", False) is not None:
        return
    from types import SimpleNamespace

    from mujoco.mjx.third_party.mujoco_warp._src import render as warp_render

    for attempt in range(3):
        try:
            warp_context._megakernel = warp_render._build_megakernel(SimpleNamespace(nlight=mj_model.nlight),
                                                                     warp_context)
            return
        except SystemError as error:
            if "recursion depth mismatch" not in str(error) or attempt == 2:
                raise


class _Pass(NamedTuple):
    """One render context: which cameras, and where each one's pixels sit in the packed outputs."""
    context: object  # mjx RenderContext: owns the warp buffers (freed with it), so it is kept alive here
    pytree: object
    cameras: tuple
    rgb_offsets: tuple
    depth_offsets: tuple


class CameraRenderer:
    """RGB images of named cameras for a fixed batch of worlds.

    mj_model: the scene's mujoco.MjModel; mx: its mjx.Model (impl='warp');
    num_worlds: B, the leading axis of every Data given to `render`; image_size: H = W in pixels;
    cache_static: trace the static geoms once for world-fixed cameras (module docstring);
    mesh_bvh: the mesh BVH builder, one of MESH_BVH_CONSTRUCTORS (None: mujoco_warp's, cuBQL);
    mesh_bvh_leaf_size: triangles per leaf of those BVHs (RENDER_MESH_BVH_LEAF_SIZE; None: mujoco_warp's 2;
        Warp's own default is 4);
    block_dim: threads per block of the render megakernel (RENDER_BLOCK_DIM; None: mujoco_warp's, 64).
    None of them changes which surface a ray hits, only how fast it is found.
    """

    def __init__(self, mj_model, mx, num_worlds: int, image_size: int,
                 cameras: Sequence[str] = ("agentview", "robot0_eye_in_hand"), protocol_flip: bool = True,
                 use_shadows: bool = False, cache_static: bool = True, mesh_bvh: str | None = None,
                 block_dim: int | None = RENDER_BLOCK_DIM,
                 mesh_bvh_leaf_size: int | None = RENDER_MESH_BVH_LEAF_SIZE):
        import mujoco

        if int(image_size) < 1:
            raise ValueError(f"image_size must be a positive pixel count, got {image_size}")
        if int(num_worlds) < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
        missing = [c for c in cameras if c not in names]
        if missing or not cameras:
            raise ValueError(f"cameras {list(cameras)}: {missing or 'none given'} not in the scene; "
                             f"the scene's cameras are {names}")
        check_mesh_bvh(mesh_bvh)
        check_mesh_bvh_leaf_size(mesh_bvh_leaf_size)
        self.mx = with_render_block_dim(mx, block_dim)
        self.mesh_bvh, self.block_dim = mesh_bvh, self.mx._impl.block_dim.render
        self.mesh_bvh_leaf_size = mesh_bvh_leaf_size
        self.num_worlds, self.image_size = int(num_worlds), int(image_size)
        self.cameras, self.protocol_flip = tuple(cameras), bool(protocol_flip)
        self._use_shadows = bool(use_shadows)

        static_geoms = static_bodies(mj_model)[mj_model.geom_bodyid]
        visual = np.isin(mj_model.geom_group, VISUAL_GEOM_GROUPS)
        fixed = fixed_cameras(mj_model, self.cameras) if cache_static else []
        self.cache_blocker = (static_cache_blocker(mj_model, use_shadows) if cache_static else "cache_static=False")
        if self.cache_blocker is None and not fixed:
            self.cache_blocker = f"none of the cameras {list(self.cameras)} is fixed to the world"
        if self.cache_blocker is None and not (visual & static_geoms).any():
            self.cache_blocker = "the scene has no static visual geoms"
        self.cached_cameras = tuple(fixed) if self.cache_blocker is None else ()
        traced = tuple(c for c in self.cameras if c not in self.cached_cameras)

        with _shared_textures(), _mesh_bvhs(mesh_bvh, mesh_bvh_leaf_size):
            self._full = (self._make_pass(mj_model, traced, VISUAL_GEOM_GROUPS, self.num_worlds, depth=False)
                          if traced else None)
            self._moving = self._background = None
            if self.cached_cameras:
                model = _regrouped(mj_model, static_geoms)
                self._moving = self._make_pass(model, self.cached_cameras, (_MOVING_GROUP,), self.num_worlds,
                                               depth=True)
                background = self._make_pass(model, self.cached_cameras, (_STATIC_GROUP,), 1, depth=True)
        if self.cached_cameras:
            self._background = self._trace_background(mj_model, background)

    def _make_pass(self, mj_model, cameras, groups, num_worlds: int, depth: bool) -> _Pass:
        context = mjx.create_render_context(
            mj_model, nworld=num_worlds, cam_res=(self.image_size, self.image_size), render_rgb=True,
            render_depth=depth, render_seg=False, use_textures=True, use_shadows=self._use_shadows,
            enabled_geom_groups=list(groups), cam_active=list(cameras))
        pytree = context.pytree()
        from mujoco.mjx.warp import render_context

        warp_context = render_context.get(pytree)
        # with cam_active given, the packed buffers hold the active cameras in the order listed
        rgb_offsets = [int(a) for a in warp_context.rgb_adr.numpy()]
        depth_offsets = [int(a) for a in warp_context.depth_adr.numpy()] if depth else []
        resolutions = warp_context.cam_res.numpy()
        _prebuild_render_kernel(warp_context, mj_model)
        if len(rgb_offsets) != len(cameras) or (depth and len(depth_offsets) != len(cameras)) or not all(
                tuple(int(v) for v in r) == (self.image_size, self.image_size) for r in resolutions):
            raise RuntimeError(f"MJX render context has offsets {rgb_offsets} / {depth_offsets} and resolutions "
                               f"{resolutions.tolist()} for cameras {list(cameras)}; expected one "
                               f"{self.image_size}x{self.image_size} image each")
        return _Pass(context, pytree, tuple(cameras), tuple(rgb_offsets), tuple(depth_offsets))

    def _trace_background(self, mj_model, background: _Pass) -> dict:
        """{camera: (packed rgb (H*W,) uint32, depth (H*W,) float32)} of the static geoms, traced once.

        Runs at construction, which may happen while an outer function is being traced (env.render
        under jit): ensure_compile_time_eval computes it then and there, from constants."""
        with jax.ensure_compile_time_eval():
            # MJX-warp's own forward at qpos0: the static geoms, fixed cameras and lights are where they
            # always are, to the bit (C MuJoCo's float64 poses, rounded, move an edge pixel)
            data = jax.jit(mjx.forward)(self.mx, mjx.make_data(mj_model, impl="warp"))
            data = mjx.refit_bvh(self.mx, data, background.pytree)
            rgb, depth, _ = mjx.render(self.mx, data, background.pytree)
            rgb, depth = np.asarray(rgb).reshape(-1), np.asarray(depth).reshape(-1)
        n = self.image_size * self.image_size
        return {cam: (rgb[r:r + n].copy(), depth[d:d + n].copy())
                for cam, r, d in zip(background.cameras, background.rgb_offsets, background.depth_offsets)}

    def render(self, data: mjx.Data) -> jnp.ndarray:
        """data: batched mjx.Data, leading axis num_worlds, kinematics current (forwarded); with
        num_worlds == 1 also a single unbatched Data.

        Returns uint8 [num_worlds, n_cameras, H, W, 3] ([n_cameras, H, W, 3] for unbatched data),
        cameras in `self.cameras` order, flipped as LIBERO's evaluation flips robosuite's
        observations (see module docstring). Jittable.
        """
        batch = data.qpos.shape[:-1]
        unbatched = batch == () and self.num_worlds == 1
        if not unbatched and batch != (self.num_worlds,):
            raise ValueError(f"render takes the whole batch: data.qpos has batch shape {batch}, but the render "
                             f"context was created for ({self.num_worlds},) worlds; build the env with "
                             f"num_worlds={batch[0] if batch else 1} (and vmap step, not render)")
        n = self.image_size * self.image_size
        pixels = {}  # camera -> packed rgb (B, H*W) uint32
        if self._full is not None:
            rgb, _ = self._trace(self._full, data, unbatched)
            for cam, offset in zip(self._full.cameras, self._full.rgb_offsets):
                pixels[cam] = jax.lax.dynamic_slice_in_dim(rgb, offset, n, axis=1)
        if self._moving is not None:
            rgb, depth = self._trace(self._moving, data, unbatched)
            for cam, r, d in zip(self._moving.cameras, self._moving.rgb_offsets, self._moving.depth_offsets):
                moving_rgb = jax.lax.dynamic_slice_in_dim(rgb, r, n, axis=1)
                moving_depth = jax.lax.dynamic_slice_in_dim(depth, d, n, axis=1)
                static_rgb, static_depth = (jnp.asarray(a) for a in self._background[cam])
                # depth 0 = the ray hit nothing; otherwise the nearer surface is the one a full trace sees
                moving_wins = (moving_depth > 0) & ((static_depth <= 0) | (moving_depth <= static_depth))
                pixels[cam] = jnp.where(moving_wins, moving_rgb, static_rgb)
        images = self._images(jnp.stack([pixels[cam] for cam in self.cameras], axis=1))
        return images[0] if unbatched else images

    def _trace(self, render_pass: _Pass, data: mjx.Data, unbatched: bool):
        """(packed rgb (B, total) uint32, depth (B, total) float32) of one context."""
        if unbatched:
            data = mjx.refit_bvh(self.mx, data, render_pass.pytree)
            rgb, depth, _ = mjx.render(self.mx, data, render_pass.pytree)
            return rgb.reshape(1, -1), depth.reshape(1, -1)
        data = jax.vmap(mjx.refit_bvh, in_axes=(None, 0, None))(self.mx, data, render_pass.pytree)
        rgb, depth, _ = jax.vmap(mjx.render, in_axes=(None, 0, None))(self.mx, data, render_pass.pytree)
        return rgb, depth

    def _images(self, pixels: jnp.ndarray) -> jnp.ndarray:
        """pixels (B, n_cameras, H*W) uint32 0xAARRGGBB -> uint8 (B, n_cameras, H, W, 3), flipped."""
        rgb = jnp.stack([(pixels >> 16) & 0xFF, (pixels >> 8) & 0xFF, pixels & 0xFF], axis=-1)
        upright = rgb.astype(jnp.uint8).reshape(*pixels.shape[:2], self.image_size, self.image_size, 3)
        robosuite_obs = upright[:, :, ::-1]  # OpenGL row order, as robosuite returns camera observations
        return robosuite_obs[:, :, ::-1, ::-1] if self.protocol_flip else robosuite_obs
