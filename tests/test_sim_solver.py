"""Env solver presets / overrides: they reach the MJX model, leave the scene alone, and the "fast"
preset still matches LIBERO's robosuite env (C MuJoCo, the scene's own solver) on a short rollout."""
import numpy as np
import pytest

from svla_jax.sim import make_env
from svla_jax.sim.env import SOLVER_PRESETS, Env, solver_model
from svla_jax.sim.fidelity import compare_with_robosuite


@pytest.fixture(scope="module")
def fast_env():
    return make_env("spatial", 0, solver="fast")


def test_fast_preset_changes_the_model_not_the_scene(fast_env):
    scene_opt = fast_env.scene.mj_model.opt
    preset = SOLVER_PRESETS["fast"]
    assert preset["iterations"] < scene_opt.iterations  # the preset is a real change for LIBERO scenes
    assert fast_env.mj_model is not fast_env.scene.mj_model
    for key, value in preset.items():
        assert getattr(fast_env.mj_model.opt, key) == value
        assert float(np.asarray(getattr(fast_env.mx.opt, key))) == pytest.approx(value)  # what MJX-warp runs with
        assert fast_env.solver[key] == value
    assert scene_opt.iterations == 100  # the cached scene keeps LIBERO's settings
    assert fast_env.solver["preset"] == "fast" and "iterations" in fast_env.solver["overridden"]


def test_default_keeps_the_scene_model(fast_env):
    scene = fast_env.scene
    model, settings = solver_model(scene.mj_model)
    assert model is scene.mj_model and settings["overridden"] == []
    assert settings["iterations"] == scene.mj_model.opt.iterations


def test_keyword_overrides_win_over_the_preset(fast_env):
    model, settings = solver_model(fast_env.scene.mj_model, "fast", solver_iterations=3, tolerance=1e-6)
    assert model.opt.iterations == 3 and model.opt.tolerance == 1e-6 and settings["iterations"] == 3
    assert fast_env.scene.mj_model.opt.iterations == 100
    with pytest.raises(ValueError, match="solver must be one of"):
        Env(fast_env.scene, solver="fastest")
    with pytest.raises(ValueError, match="iterations must be a positive integer"):
        solver_model(fast_env.scene.mj_model, solver_iterations=0)


def test_ccd_iteration_cap_reaches_mjx_warp(fast_env):
    """ccd_iterations goes to the MjModel copy and to the narrowphase's cap in the MJX-warp model."""
    capped = Env(fast_env.scene, solver="fast", ccd_iterations=8)
    assert capped.mj_model.opt.ccd_iterations == 8 and capped.solver["ccd_iterations"] == 8
    assert int(capped.mx.opt._impl.ccd_iterations) == 8  # what collision_driver's ccd kernels are built with
    assert "ccd_iterations" in capped.solver["overridden"]
    assert fast_env.scene.mj_model.opt.ccd_iterations == 35 == fast_env.solver["ccd_iterations"]
    with pytest.raises(ValueError, match="ccd_iterations must be a positive integer, got 0"):
        solver_model(fast_env.scene.mj_model, ccd_iterations=0)


def test_fast_preset_matches_robosuite(fast_env):
    # as tests/test_sim_env.py's default-solver check, same tolerances
    report = compare_with_robosuite(fast_env, n_steps=12)
    assert report["solver"]["iterations"] == SOLVER_PRESETS["fast"]["iterations"]
    assert report["eef_travel_m"] > 0.01
    assert report["max_eef_error_m"] < 5e-4
    assert report["max_object_error_m"] < 1e-3
    assert report["success_ours"] == report["success_robosuite"]
    assert 1 <= report["solver_niter_max"] <= SOLVER_PRESETS["fast"]["iterations"]
    assert np.isfinite(report["max_eef_error_m"])


def test_dense_jacobian_gives_the_sparse_physics(fast_env):
    """LIBERO scenes run MJX-warp's sparse layout ("auto" above 32 dofs); jacobian="dense" swaps in other
    solver kernels for the same physics: a 3-step rollout agrees with the sparse one to rounding."""
    import jax
    import jax.numpy as jnp

    dense = Env(fast_env.scene, solver="fast", jacobian="dense")
    assert fast_env.solver["sparse"] and fast_env.solver["jacobian"] == "AUTO"
    assert not dense.solver["sparse"] and dense.solver["jacobian"] == "DENSE"
    assert "jacobian" in dense.solver["overridden"]
    assert fast_env.scene.mj_model.opt.jacobian == 2  # mjJAC_AUTO: the cached scene keeps its own
    actions = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 7)), jnp.float32)
    finals = []
    for env in (fast_env, dense):
        rollout = jax.jit(lambda s, a, env=env: jax.lax.scan(lambda st, x: (env.step(st, x), st.data.qpos), s, a))
        final, _ = rollout(env.reset(0), actions)
        finals.append(np.asarray(final.data.qpos))
    moved = np.abs(finals[0] - np.asarray(fast_env.reset(0).data.qpos)).max()
    assert moved > 1e-3  # the arm moved, so the comparison means something
    np.testing.assert_allclose(finals[1], finals[0], atol=1e-6)
    with pytest.raises(ValueError, match=r"jacobian must be one of \('dense', 'sparse', 'auto'\), got 'csr'"):
        solver_model(fast_env.scene.mj_model, jacobian="csr")


def test_sleep_sets_the_enable_bit_on_a_copy(fast_env):
    import mujoco

    bit = int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    scene_model = fast_env.scene.mj_model
    assert not scene_model.opt.enableflags & bit and fast_env.solver["sleep"] is False  # LIBERO: off
    model, settings = solver_model(scene_model, "fast", sleep=True)
    assert model.opt.enableflags & bit and settings["sleep"] is True and "enableflags" in settings["overridden"]
    assert not scene_model.opt.enableflags & bit  # the cached scene keeps its own
    off, off_settings = solver_model(model, sleep=False)
    assert not off.opt.enableflags & bit and off_settings["sleep"] is False
    assert solver_model(scene_model, sleep=False)[0] is scene_model  # already off: nothing to copy
    with pytest.raises(ValueError, match="sleep must be True, False or None"):
        solver_model(scene_model, sleep="on")
    cg = solver_model(scene_model)[0].__copy__()
    cg.opt.solver = mujoco.mjtSolver.mjSOL_CG
    with pytest.raises(ValueError, match="sleep=True needs the Newton solver"):
        solver_model(cg, sleep=True)


def test_sleep_freezes_settled_objects_and_drops_their_rows(fast_env):
    """With the arm held still, the objects settle onto the table, fall asleep and leave the solve; their
    positions stay where the awake simulation puts them, to well within the fidelity limit (1 cm)."""
    import jax
    import jax.numpy as jnp
    import mujoco

    asleep_env = Env(fast_env.scene, solver="fast", sleep=True)
    assert asleep_env.solver["sleep"] and int(asleep_env.mx.opt.enableflags) & int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    hold = jnp.zeros((6, 7), jnp.float32).at[:, 6].set(-1.0)  # no motion, gripper open
    rows, positions = {}, {}
    for name, env in (("awake", fast_env), ("sleep", asleep_env)):
        def step(state, action, env=env):
            state = env.step(state, action)
            return state, (state.data._impl.nefc, state.data._impl.tree_awake)
        final, (nefc, awake) = jax.jit(lambda s, a: jax.lax.scan(step, s, a))(env.reset(0), hold)
        rows[name] = np.asarray(nefc).reshape(-1)
        positions[name] = np.asarray(final.data.xpos)[list(env.meta["object_body_ids"].values())]
        if name == "sleep":
            object_trees = {int(env.mj_model.body_treeid[b]) for b in env.meta["object_body_ids"].values()}
            assert not np.asarray(awake)[-1].reshape(-1)[sorted(object_trees)].any()  # all asleep at the end
        else:
            assert np.asarray(awake).all()  # without sleep every tree stays awake
    assert rows["sleep"][-1] < rows["awake"][-1] / 2, rows
    assert np.abs(positions["sleep"] - positions["awake"]).max() < 1e-3
