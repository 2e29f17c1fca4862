"""MJX env against LIBERO's robosuite env on C MuJoCo: controller, short rollout, bad input."""
import jax
import numpy as np
import pytest

from svla_jax.sim import Env, check_actions, make_env
from svla_jax.sim.fidelity import compare_with_robosuite


@pytest.fixture(scope="module")
def env():
    return make_env("spatial", 0)


def test_short_rollout_matches_robosuite(env):
    # 12 control steps = the 10 protocol wait steps and the first moves, with the OSC's
    # reset-pose quirk on step 1 (a bug there shows up as millimetres at once).
    report = compare_with_robosuite(env, n_steps=12)
    assert report["eef_travel_m"] > 0.01  # the arm really moved
    assert report["max_eef_error_m"] < 5e-4
    assert report["max_object_error_m"] < 1e-3
    assert report["success_ours"] == report["success_robosuite"]


def test_observation_layout(env):
    state = env.reset(3)
    obs = env.observe(state)
    assert obs["proprio"].shape == (8,) and obs["joint_pos"].shape == (7,)
    np.testing.assert_allclose(obs["joint_pos"], env.scene.init_states[3, 1:8], atol=1e-6)
    np.testing.assert_allclose(obs["gripper_qpos"], env.scene.init_states[3, 8:10], atol=1e-6)


def test_bad_action_shape_is_an_error(env):
    state = env.reset(0)
    with pytest.raises(ValueError, match=r"action must have shape \(7,\).*got \(6,\)"):
        env.step(state, np.zeros(6, np.float32))


def test_nonfinite_action_is_not_simulated(env):
    state = env.reset(0)
    stepped = jax.jit(env.step)(state, np.array([np.nan, 0, 0, 0, 0, 0, -1], np.float32))
    assert np.all(np.isfinite(np.asarray(stepped.data.qpos)))
    with pytest.raises(ValueError, match=r"non-finite action .* world\(s\) \[0\]"):
        check_actions(stepped)


def test_buffer_overflow_is_reported(env):
    # LIBERO-Spatial task 0 has dozens of contacts once the objects rest; one per world cannot hold them
    small = Env(env.scene, contacts_per_world=1)
    action = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)
    stepped = jax.jit(small.step)(small.reset(0), action)
    assert bool(small.buffer_overflow(stepped))
    with pytest.raises(ValueError, match=r"world\(s\) \[0\] overflowed the buffer of contacts_per_world=1.*"
                                         r"contacts_per_world=2"):
        small.check_buffers(stepped)
    fine = jax.jit(env.step)(env.reset(0), action)  # the default buffers hold it
    assert not bool(env.buffer_overflow(fine))
    env.check_buffers(fine)
    with pytest.raises(ValueError, match="constraints_per_world must be >= 1"):
        Env(env.scene, constraints_per_world=0)
