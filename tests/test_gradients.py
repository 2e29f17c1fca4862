"""jit(grad(loss)) for the tiny variant of every config (and its output shape); frozen parameters get exactly zero gradient,
trainable ones a nonzero one."""
import flax
import jax
import numpy as np
import pytest

from svla_jax.models import init_params, loss_fn
from svla_jax.models.action_heads import l1_loss
from svla_jax.trainable import trainable_mask

from model_helpers import CONFIG_FILES, tiny, tiny_eager, tiny_model


def _with_nonzero_lora_b(params):
    # A fresh adapter has lora_b = 0, which makes d loss / d lora_a exactly zero: give lora_b values
    # so that every trainable leaf is expected to receive gradient.
    flat = flax.traverse_util.flatten_dict(params)
    for i, path in enumerate(sorted(flat)):
        if path[-1] == "lora_b":
            flat[path] = 0.05 * jax.random.normal(jax.random.PRNGKey(i), flat[path].shape)
    return flax.traverse_util.unflatten_dict(flat)


@pytest.mark.parametrize("name", CONFIG_FILES)
def test_grad_runs_and_respects_freezing(name):
    _, model_config, model, params, batch = tiny_eager(name)
    params = _with_nonzero_lora_b(params)

    def loss_and_actions(p, b, key):
        actions = model.apply({"params": p}, b, train=True, rngs={"noise": key})
        return l1_loss(actions, b["actions"]), actions

    grad_fn = jax.jit(jax.value_and_grad(loss_and_actions, has_aux=True))
    (loss, actions), grads = grad_fn(params, batch, jax.random.PRNGKey(0))
    assert actions.shape == (2, model_config.action_chunk, 7) and np.isfinite(np.asarray(actions)).all()
    assert np.isfinite(float(loss)) and float(loss) > 0
    flat_grads = flax.traverse_util.flatten_dict(grads)
    mask = flax.traverse_util.flatten_dict(trainable_mask(params, model_config))
    assert any(path[0] == "siglip_text" for path in flat_grads) == ("id" in (model_config.dino_pruner,
                                                                         model_config.siglip_pruner))
    for path, grad in flat_grads.items():
        grad = np.asarray(grad)
        assert np.isfinite(grad).all(), path
        if path[0] == "siglip_text":
            assert not grad.any(), f"frozen {'/'.join(path)} got gradient"
        elif mask[path]:
            assert np.abs(grad).max() > 0, f"trainable {'/'.join(path)} got no gradient"
    trainable = [p for p, m in mask.items() if m]
    assert trainable and not any(p[0] == "siglip_text" for p in trainable)
    assert all(p[-1].startswith("lora_") for p in trainable if p[0] in ("llm", "dino", "siglip"))


def test_remat_gives_the_same_gradients():
    _, _, model, params, batch = tiny("semanticvla")
    remat_models = [tiny_model("semanticvla", **{"model.remat": "true", "model.remat_policy": policy})[2]
                    for policy in ("nothing_saveable", "dots_with_no_batch_dims_saveable")]
    assert all(m.config.remat for m in remat_models) and not model.config.remat
    # the remat models' initialisers, traced (not compiled): they make the same parameters, so share `params`
    abstract = lambda m: jax.eval_shape(lambda b: init_params(m, jax.random.PRNGKey(0), b), batch)
    shapes = jax.tree.map(lambda x: (x.shape, x.dtype), params)
    assert all(jax.tree.map(lambda x: (x.shape, x.dtype), abstract(m)) == shapes for m in remat_models)
    params = _with_nonzero_lora_b(params)
    grad = lambda m: jax.jit(jax.grad(lambda p, b: loss_fn(m, p, b, train=False)))(params, batch)
    reference = jax.tree.leaves(grad(model))
    for remat_model in remat_models:
        for a, b in zip(reference, jax.tree.leaves(grad(remat_model))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    bad = tiny_model("semanticvla", **{"model.remat": "true", "model.remat_policy": "save_everything_please"})[2]
    with pytest.raises(ValueError, match="checkpoint_policies"):
        abstract(bad)


def test_lora_backward_explicit_equals_autodiff_on_the_whole_model():
    # model.lora.backward picks lora.low_rank_update's hand-written backward (the default) or JAX's own
    _, model_config, model, params, batch = tiny("semanticvla")
    autodiff_model = tiny_model("semanticvla", **{"model.lora.backward": "autodiff"})[2]
    assert model_config.lora.backward == "explicit" and autodiff_model.config.lora.backward == "autodiff"
    params = _with_nonzero_lora_b(params)
    grad = lambda m: jax.jit(jax.grad(lambda p, b: loss_fn(m, p, b, train=False)))(params, batch)
    explicit, autodiff = grad(model), grad(autodiff_model)
    flat = flax.traverse_util.flatten_dict(autodiff)
    assert any(path[-1] == "lora_a" for path in flat)
    for path, got in flax.traverse_util.flatten_dict(explicit).items():
        np.testing.assert_allclose(np.asarray(got), np.asarray(flat[path]), atol=1e-6, err_msg="/".join(path))
