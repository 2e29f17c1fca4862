"""Camera images from MJX-warp's batch renderer (on warp's CPU device here) against LIBERO's robosuite images."""
import os
import weakref

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.sim import make_env

# ~6 GB resident and 10.4 GB at its peak (an env's first render, which builds its render contexts and kernels,
# takes ~2.4 GB, and test_single_world_env_renders_an_unbatched_state builds a second env): never beside
# test_sim_eval.py (~12 GB with its worker processes) in CI's 24 GiB, where the two together were OOM-killed
pytestmark = pytest.mark.xdist_group("sim_memory")

SIZE = 32


@pytest.fixture(scope="module")
def env():
    return make_env("spatial", 0, image_size=SIZE, num_worlds=2)


@pytest.fixture(scope="module")
def reset(env):
    """jit(vmap(env.reset)), one function for the module's tests: traced and compiled once."""
    return jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="module")
def render(env):
    """jit(env.render) (the static background cache on: the env's default), shared like `reset`."""
    return jax.jit(env.render)


@pytest.fixture(scope="module")
def robosuite_obs(env):
    """robosuite's camera observations (OpenGL row order, as LIBERO's env returns them) of init states 0, 1."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    # conftest hides CUDA (CUDA_VISIBLE_DEVICES=""), which robosuite's EGL context cannot parse
    os.environ.setdefault("MUJOCO_EGL_DEVICE_ID", "0")
    from svla_jax.sim.libero_reference import make_reference_env, set_reference_state

    ref = make_reference_env(env.scene.task, render=True, image_size=SIZE)
    images = []
    try:
        for i in range(2):
            set_reference_state(ref, env.scene.init_states[i])
            obs = ref.env._get_observations(force_update=True)
            images.append(np.stack([obs["agentview_image"], obs["robot0_eye_in_hand_image"]]))
    finally:
        ref.close()
    return np.stack(images)  # (2 worlds, 2 cameras, H, W, 3) uint8


@pytest.fixture(scope="module")
def full_trace(env):
    """jit(render) of a renderer that traces every geom at every call (no static background cache), given the
    whole mjx.Model: env.mx lacks the arrays only render contexts read (env.RENDER_ONLY_FIELDS)."""
    from mujoco import mjx

    from svla_jax.sim.render import CameraRenderer

    full = CameraRenderer(env.mj_model, mjx.put_model(env.mj_model, impl="warp"), 2, SIZE, cache_static=False)
    assert full.cached_cameras == () and full.cache_blocker == "cache_static=False"
    return jax.jit(full.render)


def _mean_abs(a, b):
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


def test_images_match_robosuite_with_protocol_flip(reset, render, robosuite_obs):
    states = reset(jnp.arange(2))
    images = np.asarray(render(states))
    assert images.shape == (2, 2, SIZE, SIZE, 3) and images.dtype == np.uint8
    policy_view = robosuite_obs[:, :, ::-1, ::-1]  # LIBERO's eval: obs[::-1, ::-1] before the policy
    for world in range(2):
        for cam in range(2):
            ours, want = images[world, cam], policy_view[world, cam]
            err = _mean_abs(ours, want)
            # Ray tracing vs OpenGL shading: same geometry, textures and camera, but lighting differs
            # by ~18/255 per pixel (measured 16-22). 30/255 allows that; a wrong orientation of the same
            # scene or a wrong camera scores 25-80 and also fails the relative check below.
            assert err < 30, (world, cam, err)
            wrong = [_mean_abs(ours, want[::-1]), _mean_abs(ours, want[:, ::-1]), _mean_abs(ours, want[::-1, ::-1]),
                     _mean_abs(ours, policy_view[world, 1 - cam])]
            assert err < 0.75 * min(wrong), (world, cam, err, wrong)


def test_render_in_scan_follows_the_arm(env, reset, render, full_trace):
    """Inside jit(lax.scan) over vmap(step) + render: both worlds open the gripper, world 0 also moves down."""
    states = reset(jnp.zeros(2, jnp.int32))
    move = jnp.zeros((4, 2, 7)).at[:, 0, 2].set(-1.0).at[:, :, 6].set(-1.0)

    def body(state, action):
        state = jax.vmap(env.step)(state, action)
        return state, env.render(state)

    first = np.asarray(render(states))
    final, frames = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(states, move)
    frames = np.asarray(frames)
    assert frames.shape == (4, 2, 2, SIZE, SIZE, 3)
    np.testing.assert_array_equal(first[0], first[1])  # same init state, same image
    np.testing.assert_array_equal(np.asarray(env.render(final)), frames[-1])  # scan output = final state's images
    # the static background cache (env.render's default) gives what a full trace of every geom gives
    np.testing.assert_array_equal(np.asarray(full_trace(final.data)), frames[-1])
    drop = float(final.data.site_xpos[1, env.robot.eef_site, 2] - final.data.site_xpos[0, env.robot.eef_site, 2])
    assert drop > 0.03  # world 0's hand is 4.4 cm lower after 4 steps
    # the wrist camera goes down with the hand (measured 17/255 mean difference at 32 px); the agentview
    # sees the small arm move (2.5/255); both differences grow as the hands separate
    wrist = [_mean_abs(frames[t, 0, 1], frames[t, 1, 1]) for t in range(4)]
    agent = [_mean_abs(frames[t, 0, 0], frames[t, 1, 0]) for t in range(4)]
    assert wrist[-1] > 8 and wrist[-1] > 2 * wrist[0], wrist
    assert agent[-1] > 0.5 and agent[-1] > agent[0], agent


def test_render_rejects_a_wrong_batch(env):
    states = jax.jit(jax.vmap(env.reset))(jnp.arange(3))
    with pytest.raises(ValueError, match=r"batch shape \(3,\).*\(2,\) worlds.*num_worlds=3"):
        env.render(states)


def test_unknown_camera_is_an_error(env):
    from svla_jax.sim.render import CameraRenderer

    with pytest.raises(ValueError, match=r"'frontcam'.*scene's cameras are"):
        CameraRenderer(env.mj_model, env.mx, 2, SIZE, cameras=("agentview", "frontcam"))


def test_single_world_env_renders_an_unbatched_state(env, reset):
    single = make_env("spatial", 0, image_size=SIZE, num_worlds=1)
    image = np.asarray(single.render(single.reset(0)))
    assert image.shape == (2, SIZE, SIZE, 3)
    # the batch reset jitted (op by op its compiles take ~8 s), rendered op by op as above
    batched = np.asarray(env.render(reset(jnp.zeros(2, jnp.int32))))
    np.testing.assert_array_equal(image, batched[0])


def test_dropped_envs_are_freed_before_the_next_env_or_renderer_is_built():
    """A dropped env lives on in reference cycles; on a GPU, the collector freeing its textures during warp's
    graph capture of the next env aborts that capture (env.release_dropped_envs), so Env() and the first render
    collect first. Both ways a loop drops an env: rebinding the name, and leaving the function that held it."""
    first = make_env("spatial", 0, image_size=SIZE, num_worlds=1)
    first.render(first.reset(0))
    first_renderer = weakref.ref(first.renderer())
    second = make_env("spatial", 0, image_size=SIZE, num_worlds=1)  # `env = make_env(...)`: `first` still bound
    del first  # freed now where no reference cycle holds it, else by the collection below
    second.render(second.reset(0))  # the renderer build collects
    assert first_renderer() is None
    second_renderer = weakref.ref(second.renderer())
    del second
    make_env("spatial", 0, image_size=SIZE, num_worlds=1)  # Env() collects
    assert second_renderer() is None


def test_static_background_cache_gives_the_full_trace(env, reset, render, full_trace):
    """agentview's static geoms traced once + its moving geoms per call = the full trace, bit for bit, at
    two initial states (after steps that move the arm: test_render_in_scan_follows_the_arm); the wrist
    camera is traced in full at every call. The full trace has the whole mjx.Model, so the env's emptied
    texture arrays are checked too."""
    from svla_jax.sim.env import RENDER_ONLY_FIELDS

    for name in RENDER_ONLY_FIELDS:  # emptied in env.mx, and the scene does have textures to lose
        assert getattr(env.mx, name).size == 0 < getattr(env.mj_model, name).size, name
    assert env.renderer().cached_cameras == ("agentview",) and env.renderer().cache_blocker is None
    states = reset(jnp.arange(2))
    cached = np.asarray(render(states))
    np.testing.assert_array_equal(cached, np.asarray(full_trace(states.data)))
    assert _mean_abs(cached[0, 0], cached[1, 0]) > 0.5  # the two initial states place the objects apart


def test_render_contexts_share_their_textures(env):
    """The wrist camera's full pass and agentview's moving-geom pass hold the same Warp textures (one copy of
    the scene's 16, not one per context); their images are checked against a renderer with its own copy
    (test_static_background_cache_gives_the_full_trace: `full_trace` is built separately)."""
    renderer = env.renderer()
    full, moving = (p.context.textures_registry for p in (renderer._full, renderer._moving))
    assert len(full) == len(moving) == env.mj_model.ntex > 0
    assert all(a is b for a, b in zip(full, moving))


def test_sah_mesh_bvhs_and_another_block_size_give_the_same_images(env, reset, render, monkeypatch):
    """Warp's SAH mesh BVHs with 4 triangles per leaf (shared by the renderer's three contexts) and 128 threads
    per block of the render megakernel find the surfaces mujoco_warp's cuBQL trees at our default 1 per leaf and
    32 threads find: the images equal the default renderer's bit for bit, after steps that move the arm."""
    import gc

    from mujoco.mjx.third_party.mujoco_warp._src import bvh as warp_bvh

    from svla_jax.sim.env import ACTION_DIM
    from svla_jax.sim.render import CameraRenderer

    builds, build_mesh_bvh = [], warp_bvh.build_mesh_bvh

    def recorded(mjm, meshid, constructor="sah", leaf_size=2):
        builds.append((constructor, leaf_size))
        return build_mesh_bvh(mjm, meshid, constructor=constructor, leaf_size=leaf_size)

    monkeypatch.setattr(warp_bvh, "build_mesh_bvh", recorded)
    tuned = CameraRenderer(env.mj_model, env.mx, 2, SIZE, env.cameras, mesh_bvh="sah", block_dim=128,
                           mesh_bvh_leaf_size=4)
    monkeypatch.undo()
    # render.RENDER_BLOCK_DIM and RENDER_MESH_BVH_LEAF_SIZE: the default renderer the images are compared with
    assert (tuned.mesh_bvh, tuned.block_dim, env.renderer().block_dim) == ("sah", 128, 32)
    assert env.renderer().mesh_bvh_leaf_size == 1
    assert set(builds) == {("sah", 4)} and len(builds) <= env.mj_model.nmesh  # once per distinct mesh
    meshes = [p.context.mesh_registry for p in (tuned._full, tuned._moving)]
    assert len(meshes[0]) == env.mj_model.nmesh > 0 and list(meshes[0]) == list(meshes[1])  # the same wp.Mesh ids
    step = jax.jit(jax.vmap(env.step))
    states = reset(jnp.arange(2))
    for _ in range(2):
        states = step(states, jnp.full((2, ACTION_DIM), 0.5))
    np.testing.assert_array_equal(np.asarray(jax.jit(tuned.render)(states.data)), np.asarray(render(states)))
    del tuned
    gc.collect()


def test_bad_render_settings_are_errors(env):
    from svla_jax.sim.env import Env
    from svla_jax.sim.render import CameraRenderer

    with pytest.raises(ValueError, match="mesh_bvh must be one of .*'sah'.* got 'fast'"):
        Env(env.scene, num_worlds=1, image_size=SIZE, render_mesh_bvh="fast")
    with pytest.raises(ValueError, match="got 48"):  # at construction, not at the first render
        Env(env.scene, num_worlds=1, image_size=SIZE, render_block_dim=48)
    with pytest.raises(ValueError, match="mesh_bvh must be one of"):
        CameraRenderer(env.mj_model, env.mx, 2, SIZE, mesh_bvh="bvh")
    with pytest.raises(ValueError, match="multiple of 32 in \\[32, 1024\\], got 100"):
        CameraRenderer(env.mj_model, env.mx, 2, SIZE, block_dim=100)
    with pytest.raises(ValueError, match="leaf size must be a whole number of triangles in \\[1, 64\\], got 0"):
        Env(env.scene, num_worlds=1, image_size=SIZE, render_mesh_bvh_leaf_size=0)


def test_static_background_cache_is_skipped_where_it_would_not_be_exact(env):
    from svla_jax.sim.render import fixed_cameras, static_cache_blocker

    assert static_cache_blocker(env.mj_model, use_shadows=False) is None
    assert "shadows" in static_cache_blocker(env.mj_model, use_shadows=True)
    assert fixed_cameras(env.mj_model, ["robot0_eye_in_hand", "agentview"]) == ["agentview"]


def test_static_bodies_and_fixed_cameras():
    import mujoco

    from svla_jax.sim.render import fixed_cameras, static_bodies, static_cache_blocker

    m = mujoco.MjModel.from_xml_string("""<mujoco><worldbody>
      <camera name="world_cam"/><camera name="tracking" mode="trackcom"/>
      <body name="table"><geom size=".1"/><body name="leg"><geom size=".1"/></body></body>
      <body name="arm"><joint type="hinge"/><geom size=".1"/>
        <body name="hand"><geom size=".1"/><camera name="hand_cam"/></body></body>
      <body name="target" mocap="true"><geom size=".1" contype="0" conaffinity="0"/></body>
    </worldbody></mujoco>""")
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(m.nbody)]
    assert dict(zip(names, static_bodies(m).tolist())) == {
        "world": True, "table": True, "leg": True, "arm": False, "hand": False, "target": False}
    assert fixed_cameras(m, ["world_cam", "tracking", "hand_cam"]) == ["world_cam"]
    assert "mocap" in static_cache_blocker(m, use_shadows=False)
