"""MJX-warp step1 -> ctrl -> step2 against forward -> ctrl -> step, on a LIBERO scene."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from svla_jax.sim import controller, split_step
from svla_jax.sim.env import Env
from svla_jax.sim.scene import load_scene

SUBSTEPS = 6
SETTLE_STEPS = 3  # LIBERO's init states have the objects just above their supports: contacts from step 3


@pytest.fixture(scope="module")
def env():
    return Env(load_scene("spatial", 0), num_worlds=2, substep="split")


def _settled(env, batched: bool) -> mjx.Data:
    """Forwarded data of init state 0 (and 1), after SETTLE_STEPS still control steps: in contact."""
    reset, step = (jax.vmap(env.reset), jax.vmap(env.step)) if batched else (env.reset, env.step)
    state = jax.jit(reset)(jnp.arange(2) if batched else 0)
    still = jnp.zeros((2, 7) if batched else (7,), jnp.float32).at[..., 6].set(-1.0)
    for _ in range(SETTLE_STEPS):
        state = jax.jit(step)(state, still)
    forward = (lambda d: mjx.forward(env.mx, d))
    forward = jax.vmap(forward) if batched else forward
    return jax.jit(forward)(state.data)


def _ctrls(env, n, seed):
    """(n, nu) actuator commands: arm torques at 30 % of their limits, fingers anywhere in range."""
    lo, hi = env.mj_model.actuator_ctrlrange.T
    u = np.random.default_rng(seed).uniform(-1, 1, (n, env.mj_model.nu))
    return jnp.asarray((lo + hi) / 2 + 0.3 * (hi - lo) / 2 * u, jnp.float32)


def _rollout(env, data, ctrls, split: bool):
    """Per substep: what the controller reads, then the state after the physics step."""
    mx = env.mx

    def substep(d, ctrl):
        arm = controller.arm_state(mx, d, env.robot)
        d = d.replace(ctrl=ctrl)
        d = split_step.step1(mx, split_step.step2(mx, d)) if split else mjx.forward(mx, mjx.step(mx, d))
        return d, (arm, d.qpos, d.qvel, d.xpos, d.site_xpos, d.qfrc_bias, d._impl.nacon, d._impl.nefc)

    return jax.lax.scan(substep, data, ctrls)[1]


def _assert_same(old, new):
    names = ("arm", "qpos", "qvel", "xpos", "site_xpos", "qfrc_bias", "nacon", "nefc")
    for name, a, b in zip(names, old, new):
        for leaf_a, leaf_b in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_allclose(np.asarray(leaf_b), np.asarray(leaf_a), rtol=1e-5, atol=1e-6, err_msg=name)


def test_split_step_matches_forward_step(env):
    assert split_step.available(), split_step.unavailable_reason()
    assert split_step.unsupported_reason(env.mj_model) is None
    data = _settled(env, batched=False)
    ctrls = _ctrls(env, SUBSTEPS, 0)
    run = jax.jit(_rollout, static_argnums=(0, 3))
    old, new = run(env, data, ctrls, False), run(env, data, ctrls, True)
    assert float(jnp.abs(old[1][-1] - data.qpos).max()) > 1e-5  # the state really moved
    assert int(old[-2].min()) > 10  # with contacts and constraint rows
    _assert_same(old, new)


def test_split_step_vmapped(env):
    data = _settled(env, batched=True)
    ctrls = jnp.stack([_ctrls(env, SUBSTEPS, 1), _ctrls(env, SUBSTEPS, 2)], 1)  # (substeps, worlds, nu)
    run = jax.jit(lambda d, c, split: jax.vmap(lambda dd, cc: _rollout(env, dd, cc, split), (0, 1))(d, c),
                  static_argnums=2)
    old, new = run(data, ctrls, False), run(data, ctrls, True)
    assert not np.allclose(np.asarray(old[1][0]), np.asarray(old[1][1]))  # two different worlds (leading axis)
    assert int(old[-2].min()) > 10
    _assert_same(old, new)


def test_env_step_modes_agree(env):
    # Whole control steps (25 substeps, stale first controller, gripper ramp) in both modes, 2 worlds.
    old_env = Env(env.scene, num_worlds=2, substep="forward_step")
    actions = jnp.asarray([[0.5, -0.3, -0.4, 0.1, 0.0, 0.2, 1.0], [-0.2, 0.4, 0.3, 0.0, -0.1, 0.0, -1.0]],
                          jnp.float32)

    def roll(e):
        s = jax.jit(jax.vmap(e.reset))(jnp.arange(2))
        step = jax.jit(jax.vmap(e.step))
        s = step(step(s, actions), actions)
        return jax.vmap(e.observe)(s)["proprio"], s.data.qpos, s.finger_action

    for a, b in zip(roll(old_env), roll(env)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=2e-6)


def test_unavailable_bridge_falls_back(env, monkeypatch):
    monkeypatch.setattr(split_step, "_IMPORT_ERROR", "AttributeError: no _step_shim")
    with pytest.raises(RuntimeError, match=rf"mujoco {mujoco.__version__}.*no _step_shim"):
        split_step.step1(env.mx, None)
    with pytest.warns(UserWarning, match="falls back to substep='forward_step'"):
        fallback = Env(env.scene, num_worlds=1)
    assert fallback.substep_mode == "forward_step"


def test_unsupported_models():
    rk4 = mujoco.MjModel.from_xml_string('<mujoco><option integrator="RK4"/><worldbody/></mujoco>')
    assert "RK4" in split_step.unsupported_reason(rk4)
    sleepy = mujoco.MjModel.from_xml_string('<mujoco><option><flag sleep="enable"/></option><worldbody/></mujoco>')
    assert split_step.unsupported_reason(sleepy) is None  # step1 runs forward's wake first


def test_split_step_with_sleep_matches_forward_step(env):
    """Island sleeping on: the objects settle, fall asleep, and both substep modes agree on the way,
    the sleep state included (split's step1 wakes trees as forward does, split_step's docstring)."""
    envs = {mode: Env(env.scene, num_worlds=2, substep=mode, solver="fast", sleep=True)
            for mode in ("split", "forward_step")}
    assert envs["split"].substep_mode == "split"
    still = jnp.zeros((2, 7), jnp.float32).at[:, 6].set(-1.0)

    def roll(e):
        def control_step(s, _):
            s = jax.vmap(e.step)(s, still)
            return s, (s.data.qpos, s.data._impl.tree_awake, s.data._impl.nefc)
        return jax.jit(lambda s: jax.lax.scan(control_step, s, None, length=5)[1])(
            jax.jit(jax.vmap(e.reset))(jnp.arange(2)))

    split, old = roll(envs["split"]), roll(envs["forward_step"])
    assert not np.asarray(old[1][-1])[:, 1:].any()  # the objects' trees (1..) are asleep at the end
    np.testing.assert_array_equal(np.asarray(split[1]), np.asarray(old[1]))  # same trees asleep, step by step
    np.testing.assert_array_equal(np.asarray(split[2]), np.asarray(old[2]))
    np.testing.assert_allclose(np.asarray(split[0]), np.asarray(old[0]), rtol=1e-5, atol=2e-6)
