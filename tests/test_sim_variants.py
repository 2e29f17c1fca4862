"""Several tasks of a suite in one MJX program: the model fields they differ in, found and refused as they
should be, and worlds of two LIBERO-Spatial tasks in one Env stepping as each task's own Env does, with each
world judged by its own task's goal."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from svla_jax.sim import Env
from svla_jax.sim.scene import load_scene
from svla_jax.sim.variants import IncompatibleScenesError, differing_fields


def test_spatial_differs_in_fixture_poses_only_and_object_is_refused():
    spatial = [load_scene("spatial", t) for t in (0, 3)]
    fields = differing_fields(spatial)
    assert sorted(fields) == ["body_pos", "body_quat"] and fields["body_pos"].shape[0] == 2
    with pytest.raises(IncompatibleScenesError, match="object/1 against object/0: model field .* differs"):
        differing_fields([load_scene("object", 0), load_scene("object", 1)])


def test_worlds_of_two_tasks_step_as_their_own_envs():
    base, other = load_scene("spatial", 0), load_scene("spatial", 3)
    trivially_done = dataclasses.replace(other, meta={**other.meta, "goal": [{"kind": "true"}]})
    env = Env(base, num_worlds=2, variants=[base, other], image_size=32)
    assert not env.render_cache  # the tasks place their static fixtures differently
    actions = jnp.asarray([[0.4, -0.2, -0.3, 0.0, 0.0, 0.1, -1.0]] * 2, jnp.float32)
    step = jax.jit(jax.vmap(env.step))
    states = jax.jit(jax.vmap(env.reset))(jnp.asarray([env.init_index(0, 2), env.init_index(1, 2)]))
    np.testing.assert_array_equal(np.asarray(states.variant), [0, 1])
    # the fixtures stand where each task's own model puts them
    for world, scene in enumerate((base, other)):
        data = mujoco.MjData(scene.mj_model)
        data.qpos[:] = scene.init_states[2][1:1 + scene.mj_model.nq]
        mujoco.mj_forward(scene.mj_model, data)
        np.testing.assert_allclose(np.asarray(states.data.xpos[world]), data.xpos, atol=1e-5)
    for _ in range(2):
        states = step(states, actions)
    single = Env(other, num_worlds=2, image_size=32, render_cache=False)
    own = jax.jit(jax.vmap(single.reset))(jnp.asarray([2, 2]))
    own_step = jax.jit(jax.vmap(single.step))
    for _ in range(2):
        own = own_step(own, actions)
    # the same program for the same world: identical, contacts with the fixtures included
    for field in ("qpos", "qvel", "xpos", "geom_xpos"):
        np.testing.assert_array_equal(np.asarray(getattr(states.data, field)[1]),
                                      np.asarray(getattr(own.data, field)[1]), err_msg=field)
    np.testing.assert_array_equal(np.asarray(jax.jit(env.render)(states))[1],
                                  np.asarray(jax.jit(single.render)(own))[1])
    # each world is judged by its own task's goal
    judged = Env(base, num_worlds=2, variants=[base, trivially_done])
    np.testing.assert_array_equal(np.asarray(judged.success(states)), [False, True])
