"""Evaluation I/O against the training-side NumPy / OpenCV code, and the rollout's bookkeeping on a toy env."""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.evaluation import policy_io
from svla_jax.evaluation.rollout import Protocol, make_rollout
from svla_jax.data import gripper, image_transforms, normalization

from model_helpers import tiny

STATS = {"action": {"q01": [-0.5, -0.4, -0.3, -0.2, -0.1, 0.0, 0.0], "q99": [0.5, 0.4, 0.3, 0.2, 0.1, 0.3, 1.0],
                    "min": [-1, -1, -1, -1, -1, 0.0, 0], "max": [1, 1, 1, 1, 1, 0.0, 1],
                    "mask": [True] * 6 + [False]},
         "proprio": {"q01": [-0.2] * 8, "q99": [0.3] * 8, "min": [-1] * 7 + [0.1], "max": [1] * 7 + [0.1]}}


def test_normalisation_on_jax_matches_numpy():
    rng = np.random.default_rng(0)
    for key in ("action", "proprio"):
        bounds = normalization.Bounds.from_statistics(STATS[key])
        x = rng.uniform(-0.8, 0.8, (50, len(bounds.q01))).astype(np.float32)
        np.testing.assert_allclose(jax.jit(lambda v: normalization.normalize(v, bounds, xp=jnp))(x),
                                   normalization.normalize(x, bounds), atol=1e-6)
        np.testing.assert_allclose(jax.jit(lambda v: normalization.unnormalize(v, bounds, xp=jnp))(x),
                                   normalization.unnormalize(x, bounds), atol=1e-6)


def test_env_actions_are_unnormalised_with_liberos_gripper_command():
    bounds = normalization.Bounds.from_statistics(STATS["action"])
    y = np.random.default_rng(1).uniform(-1, 1, (4, 8, 7)).astype(np.float32)
    y[..., -1] = np.array([0.0, 0.2, 0.5, 0.7, 1.0, 0.49, 0.51, 0.9])  # open fractions, 0.5 exactly included
    got = np.asarray(policy_io.to_env_actions(jnp.asarray(y), bounds))
    np.testing.assert_allclose(got[..., :6], normalization.unnormalize(y, bounds)[..., :6], atol=1e-6)
    np.testing.assert_array_equal(got[..., 6], gripper.open_fraction_to_gripper_command(y[..., 6]))
    assert set(np.unique(got[..., 6])) == {-1.0, 0.0, 1.0}


@pytest.mark.parametrize("render_size,size,crop", [(256, 224, False), (256, 224, True), (128, 56, True),
                                                   (256, 56, False), (56, 56, False)])
def test_image_preprocessing_matches_the_training_resize(render_size, size, crop):
    images = np.random.default_rng(2).integers(0, 256, (3, render_size, render_size, 3)).astype(np.uint8)
    reference = np.stack([(image_transforms.center_crop_and_resize if crop else image_transforms.resize_image)(
        image, size) for image in images])
    got = np.asarray(policy_io.preprocess_images(jnp.asarray(images), size, crop))
    assert got.shape == reference.shape and got.dtype == np.uint8
    difference = np.abs(got.astype(int) - reference.astype(int))
    # area averaging is exact; bilinear differs from OpenCV's fixed-point arithmetic by at most one level
    assert difference.max() <= 1 and difference.mean() < 0.2, (difference.mean(), difference.max())


def test_act_fn_is_the_model_on_the_normalised_batch():
    config, model_config, model, params, batch = tiny("semanticvla")
    worlds, size = 2, model_config.dino.image_size
    prompt = policy_io.Prompt(np.asarray(batch["prompt_tokens"][0]), np.asarray(batch["prompt_mask"][0]),
                              np.asarray(batch["text_tokens"][0]), np.asarray(batch["text_mask"][0]))
    act = policy_io.make_act_fn(model, model_config, STATS, prompt, center_crop=False)
    images = jax.random.randint(jax.random.PRNGKey(3), (worlds, 2, size, size, 3), 0, 256).astype(jnp.uint8)
    proprio = jax.random.uniform(jax.random.PRNGKey(4), (worlds, 8), minval=-0.3, maxval=0.4)
    got = np.asarray(jax.jit(act)(params, images, proprio))
    proprio_bounds = normalization.Bounds.from_statistics(STATS["proprio"])
    manual = {"images": images, "proprio": normalization.normalize(np.asarray(proprio), proprio_bounds),
              **{k: np.repeat(np.asarray(batch[k][:1]), worlds, 0) for k in
                 ("prompt_tokens", "prompt_mask", "text_tokens", "text_mask")}}
    # jitted: op by op, every op of the forward compiles on its own, which takes ~3x as long
    normalized = np.asarray(jax.jit(lambda p, b: model.apply({"params": p}, b, train=False))(params, manual))
    action_bounds = normalization.Bounds.from_statistics(STATS["action"])
    expected = normalization.unnormalize(normalized, action_bounds)
    expected[..., 6] = gripper.open_fraction_to_gripper_command(expected[..., 6])
    assert got.shape == (worlds, model_config.action_chunk, 7)
    np.testing.assert_allclose(got[..., :6], expected[..., :6], atol=1e-4)
    np.testing.assert_array_equal(got[..., 6], expected[..., 6])
    # the rollout's cached instruction (encoded once for the prompt, tiled over the worlds): the same chunk
    instruction = jax.jit(policy_io.make_instruction_fn(model, prompt), static_argnums=1)(params, worlds)
    cached = np.asarray(jax.jit(act)(params, images, proprio, instruction))
    np.testing.assert_allclose(cached, got, atol=1e-6)


def test_worlds_of_several_tasks_follow_their_own_prompt():
    # one program over two tasks (svla_jax.evaluation.tasks.evaluate_tasks): world w reads prompt row world_task[w], and
    # acts as a one-task act function with that row would; the cached instruction likewise
    config, model_config, model, params, batch = tiny("semanticvla")
    keys = ("prompt_tokens", "prompt_mask", "text_tokens", "text_mask")
    rows = {k: np.asarray(batch[k][:2]) for k in keys}
    assert not np.array_equal(rows["prompt_tokens"][0], rows["prompt_tokens"][1])
    world_task = np.asarray([1, 0, 1])
    size = model_config.dino.image_size
    images = jax.random.randint(jax.random.PRNGKey(5), (3, 2, size, size, 3), 0, 256).astype(jnp.uint8)
    proprio = jax.random.uniform(jax.random.PRNGKey(6), (3, 8), minval=-0.3, maxval=0.4)
    prompts = policy_io.Prompt(*(rows[k] for k in keys))
    act = policy_io.make_act_fn(model, model_config, STATS, prompts, center_crop=False, world_task=world_task)
    encode = policy_io.make_instruction_fn(model, prompts, world_task=world_task)
    got = np.asarray(jax.jit(act)(params, images, proprio))
    cached = np.asarray(jax.jit(act)(params, images, proprio, jax.jit(encode, static_argnums=1)(params, 3)))
    for task in (0, 1):
        one = policy_io.Prompt(*(rows[k][task] for k in keys))
        alone = np.asarray(jax.jit(policy_io.make_act_fn(model, model_config, STATS, one, center_crop=False))(
            params, images, proprio))
        worlds = world_task == task
        np.testing.assert_allclose(got[worlds], alone[worlds], atol=1e-5)
        np.testing.assert_allclose(cached[worlds], alone[worlds], atol=1e-5)
    with pytest.raises(ValueError, match="2 prompts need world_task"):
        policy_io.make_act_fn(model, model_config, STATS, prompts, center_crop=False)
    with pytest.raises(ValueError, match=r"prompt rows in \[0, 2\)"):
        policy_io.make_instruction_fn(model, prompts, world_task=[0, 2])


def test_act_fn_rejects_statistics_of_another_action_space():
    config, model_config, model, params, batch = tiny("semanticvla")
    stats = {"action": {k: v[:6] for k, v in STATS["action"].items()}, "proprio": STATS["proprio"]}
    prompt = policy_io.Prompt(*(np.zeros(4, t) for t in (np.int32, bool, np.int32, bool)))
    with pytest.raises(ValueError, match="action entry has 6 dims, the model predicts 7"):
        policy_io.make_act_fn(model, model_config, stats, prompt, center_crop=False)


class ToyState(NamedTuple):
    x: jax.Array
    bad_action: jax.Array


class ToyEnv:
    """A 1-D point per world: action[0] moves it; success when x >= 1. Images encode x (for frame checks)."""

    image_size = 4

    def __init__(self, num_worlds):
        self.num_worlds = num_worlds

    def renderer(self):
        return None

    def reset(self, index):
        return ToyState(x=jnp.zeros(()), bad_action=jnp.zeros((), bool))

    def step(self, state, action):
        return ToyState(x=state.x + action[0], bad_action=state.bad_action | ~jnp.all(jnp.isfinite(action)))

    def observe(self, state):
        return {"proprio": jnp.stack([state.x] * 8)}

    def render(self, states):
        value = jnp.clip(states.x * 100, 0, 255).astype(jnp.uint8)
        return jnp.broadcast_to(value[:, None, None, None, None], (self.num_worlds, 2, 4, 4, 3))

    def success(self, states):
        return states.x >= 1.0

    def buffer_overflow(self, states):
        return states.x > 100.0  # stands in for a physics buffer outgrown


def test_rollout_latches_success_at_the_first_step_within_the_limit():
    # speeds per world (exact in binary): 1/8 -> success after 8 steps; 1/4 -> 4; 1/16 -> 16 > max_steps: never
    speeds = jnp.array([0.125, 0.25, 0.0625, 0.0])
    env = ToyEnv(4)

    def act(params, images, proprio):
        assert images.shape == (4, 2, 4, 4, 3)
        return jnp.zeros((4, 3, 7)).at[:, :, 0].set(params[:, None])

    protocol = Protocol(max_steps=12, exec_steps=3, wait_steps=2, video_worlds=2)
    calls = []
    out = jax.block_until_ready(make_rollout(env, act, protocol, progress=calls.append)(speeds, jnp.arange(4)))
    np.testing.assert_array_equal(out.success, [True, True, False, False])
    np.testing.assert_array_equal(out.success_step, [8, 4, -1, -1])
    assert out.video.shape == (protocol.num_queries, 2, 4, 4, 3) == (4, 2, 4, 4, 3)
    # final frame: after the chunk in which the world succeeded (world 0: steps 7-9, x = 9/8 -> 112; world 1:
    # steps 4-6, x = 6/4 -> 150), else at the end (12/16 -> 75)
    np.testing.assert_array_equal(out.final_frames[:, 0, 0, 0], [112, 150, 75, 0])
    assert len(calls) == protocol.num_queries
    assert not np.asarray(out.bad_action).any() and not np.asarray(out.buffer_overflow).any()


def test_rollout_reports_nonfinite_actions():
    env = ToyEnv(2)
    act = lambda params, images, proprio: jnp.full((2, 2, 7), params)
    out = make_rollout(env, act, Protocol(max_steps=2, exec_steps=2, wait_steps=0))(jnp.nan, jnp.arange(2))
    assert np.asarray(out.bad_action).all()


def test_rollout_reports_outgrown_physics_buffers():
    env = ToyEnv(2)  # its buffer_overflow stands in for MJX-warp's latched overflow bits: x > 100
    act = lambda params, images, proprio: jnp.zeros((2, 2, 7)).at[:, :, 0].set(params[:, None])
    out = make_rollout(env, act, Protocol(max_steps=2, exec_steps=2, wait_steps=0))(jnp.array([60.0, 1.0]),
                                                                                    jnp.arange(2))
    np.testing.assert_array_equal(out.buffer_overflow, [True, False])
