"""BDDL goal predicates in JAX against LIBERO's own predicate code on C MuJoCo, same states."""
import dataclasses

import jax
import numpy as np
import pytest

from svla_jax.sim import Env
from svla_jax.sim.libero_reference import make_reference_env, reference_success, set_reference_state
from svla_jax.sim.scene import load_scene


def _satisfying_state(scene, ref) -> np.ndarray:
    """A copy of init state 0 edited so the (single-clause) goal holds, via LIBERO's own model."""
    m, flat = scene.mj_model, scene.init_states[0].copy()
    clause = scene.meta["goal"][0]
    if clause["kind"] in ("open", "close", "turnon", "turnoff"):
        margin = 0.05 if clause["comparator"].startswith(">") else -0.05
        for adr in clause["qpos_adr"]:
            flat[1 + adr] = clause["threshold"] + margin
    elif clause["kind"] == "in_site":
        set_reference_state(ref, flat)
        site_pos = ref.env.sim.data.site_xpos[clause["site_id"]]
        adr = m.jnt_qposadr[m.body_jntadr[clause["body"]]]
        flat[1 + adr:1 + adr + 3] = site_pos  # the object's free joint origin at the region's centre
    else:
        raise AssertionError(f"test has no edit for {clause['kind']}")
    return flat


@pytest.mark.parametrize("suite,task_id", [("goal", 0), ("object", 0)])
def test_goal_agrees_with_libero(suite, task_id):
    scene = load_scene(suite, task_id)
    ref = make_reference_env(scene.task)
    try:
        states = np.stack([scene.init_states[0], _satisfying_state(scene, ref)])
        expected = []
        for flat in states:
            set_reference_state(ref, flat)
            expected.append(reference_success(ref))
    finally:
        ref.close()
    assert expected == [False, True]  # the edit really flips LIBERO's own check
    env = Env(dataclasses.replace(scene, init_states=states))
    reset, success = jax.jit(env.reset), jax.jit(env.success)  # two compiles, not one per op
    ours = [bool(np.asarray(success(reset(i)))) for i in range(len(states))]
    assert ours == expected
