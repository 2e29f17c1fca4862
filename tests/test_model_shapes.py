"""Shapes of every module, on tiny configs and on abstract full-size ones."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.models.action_heads import ActionHead
from svla_jax.models.dense_fuser import DenseFusion
from svla_jax.models.id_pruner import IDPruner
from svla_jax.models.llama import Llama, LlamaConfig
from svla_jax.models.masks import attention_mask
from svla_jax.models.projectors import FusedProjector, MLPProjector
from svla_jax.models.sa_pruner import FiLM, SAPruner
from svla_jax.models.siglip_text import SiglipTextTower, TextConfig
from svla_jax.models.vit import VisionTower, dinov2_large_reg4, siglip_so400m, ViTConfig

from model_helpers import tiny

KEY = jax.random.PRNGKey(0)


def init_apply(module, *args, method=None, **kwargs):
    variables = module.init(KEY, *args, method=method, **kwargs)
    return module.apply(variables, *args, method=method, **kwargs)


def test_vision_towers():
    for config in (ViTConfig(image_size=28, patch_size=7, width=32, depth=2, num_heads=2, mlp_dim=64,
                             num_registers=4, class_token=True, layer_scale=True),
                   ViTConfig(image_size=28, patch_size=7, width=48, depth=2, num_heads=2, mlp_dim=96,
                             gelu_approximate=True, map_head=True)):
        tower = VisionTower(config)
        images = jnp.zeros((3, 28, 28, 3), jnp.uint8)
        tokens = init_apply(tower, images)
        assert tokens.shape == (3, config.num_prefix_tokens + 16, config.width)
        embedded = init_apply(tower, images, method=VisionTower.embed)
        assert embedded.shape == tokens.shape
    variables = tower.init(KEY, images)
    pooled = tower.apply(variables, tokens, method=VisionTower.pool)
    assert pooled.shape == (3, 48)
    with pytest.raises(ValueError, match="resize"):
        tower.apply(variables, jnp.zeros((1, 32, 32, 3)))


def test_full_size_tower_shapes():
    for config, prefix in ((dinov2_large_reg4(), 5), (siglip_so400m(), 0)):
        out = jax.eval_shape(lambda: init_apply(VisionTower(config), jnp.zeros((1, 224, 224, 3))))
        assert out.shape == (1, prefix + 256, config.width)


def test_text_tower():
    config = TextConfig(vocab_size=50, max_len=10, width=32, depth=2, num_heads=2, mlp_dim=64, projection_dim=24)
    tokens, mask = jnp.ones((2, 10), jnp.int32), jnp.ones((2, 10), bool)
    per_token, pooled = init_apply(SiglipTextTower(config), tokens, mask)
    assert per_token.shape == (2, 10, 32) and pooled.shape == (2, 24)


def test_llama():
    config = LlamaConfig(vocab_size=100, width=32, depth=2, num_heads=4, num_kv_heads=2, mlp_dim=64)
    llm = Llama(config)
    embeds = jnp.ones((2, 7, 32))
    mask = attention_mask(jnp.ones((2, 7), bool), "causal")
    positions = jnp.broadcast_to(jnp.arange(7), (2, 7))
    variables = llm.init(KEY, embeds, mask, positions)
    assert llm.apply(variables, embeds, mask, positions).shape == (2, 7, 32)
    assert llm.apply(variables, jnp.ones((2, 7), jnp.int32), method=Llama.embed).shape == (2, 7, 32)
    assert llm.apply(variables, embeds, method=Llama.logits).shape == (2, 7, 100)


def test_pruners_fusers_projectors_heads():
    patches, text, text_mask = jnp.ones((2, 16, 24)), jnp.ones((2, 6, 40)), jnp.ones((2, 6), bool)
    out = init_apply(IDPruner(num_lv=4, num_vl=3), patches, text, text_mask)
    assert out["lv_tokens"].shape == (2, 4, 24) and out["vl_tokens"].shape == (2, 3, 24)
    assert out["lv_indices"].shape == (2, 4) and out["vl_indices"].shape == (2, 3)

    gamma, beta = init_apply(FiLM(24), jnp.ones((2, 64)))
    assert gamma.shape == beta.shape == (2, 24)
    sa = SAPruner(num_agg=5, width=24, depth=2)
    variables = sa.init(KEY, jnp.ones((2, 16, 24)), method=SAPruner.append)
    appended = sa.apply(variables, jnp.ones((2, 16, 24)), method=SAPruner.append)
    assert appended.shape == (2, 21, 24)
    assert sa.apply(variables, appended, method=SAPruner.extract).shape == (2, 5, 24)

    dino, siglip = init_apply(DenseFusion(), jnp.ones((2, 16, 24)), jnp.ones((2, 16, 40)))
    assert dino.shape == (2, 16, 24) and siglip.shape == (2, 16, 40)
    assert init_apply(FusedProjector(64), jnp.ones((2, 5, 64))).shape == (2, 5, 64)
    assert init_apply(MLPProjector(64), jnp.ones((2, 8))).shape == (2, 64)
    for kind, tokens in (("sa_coupler", 3), ("single", 7)):
        assert init_apply(ActionHead(kind, hidden=32), jnp.ones((2, 8, tokens * 32))).shape == (2, 8, 7)


def test_policy_output_shape_and_selections():
    # (every other config's output shape is checked by test_gradients, which runs them all)
    _, model_config, model, params, batch = tiny("semanticvla")
    actions, aux = jax.jit(lambda p, b: model.apply({"params": p}, b, return_aux=True))(params, batch)
    assert actions.shape == (2, model_config.action_chunk, 7) and actions.dtype == jnp.float32
    assert np.isfinite(np.asarray(actions)).all()
    views = 2 * model_config.num_images
    assert aux["siglip_lv_indices"].shape == (views, model_config.num_kept_tokens)
    assert aux["siglip_vl_indices"].shape == (views, model_config.num_vl_tokens)
    assert int(aux["siglip_lv_indices"].max()) < model_config.siglip.num_patches


def test_policy_rejects_bad_batches():
    _, model_config, model, params, batch = tiny("semanticvla")
    bad = dict(batch, images=batch["images"][:, :1])
    with pytest.raises(ValueError, match="expected \\[B, 2, H, W, 3\\]"):
        model.apply({"params": params}, bad)
    bad = dict(batch, proprio=batch["proprio"][:, :5])
    with pytest.raises(ValueError, match="proprio"):
        model.apply({"params": params}, bad)


def test_patch_embed_is_the_strided_convolution():
    """PatchEmbed (reshape + one GEMM) against a NumPy loop over patches and against lax's strided conv,
    with the kernel laid out as nn.Conv's [p, p, C, D] (what the porting tables fill)."""
    import flax.linen as nn
    import numpy as np

    from svla_jax.models.vit import PatchEmbed

    p, width = 7, 12
    pixels = jax.random.normal(jax.random.PRNGKey(0), (2, 21, 14, 3))
    module = PatchEmbed(p, width)
    params = module.init(jax.random.PRNGKey(1), pixels)["params"]
    params = jax.tree.map(lambda x: x + jax.random.normal(jax.random.PRNGKey(2), x.shape), params)  # non-zero bias
    assert jax.tree.map(jnp.shape, params) == {"proj": {"kernel": (p, p, 3, width), "bias": (width,)}}
    out = np.asarray(module.apply({"params": params}, pixels))
    kernel, bias, x = np.asarray(params["proj"]["kernel"]), np.asarray(params["proj"]["bias"]), np.asarray(pixels)
    expected = np.stack([np.stack([np.einsum("pqc,pqcd->d", x[b, i * p:(i + 1) * p, j * p:(j + 1) * p], kernel) + bias
                                   for i in range(3) for j in range(2)]) for b in range(2)])
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)
    conv = nn.Conv(width, (p, p), strides=p, padding="VALID").apply({"params": params["proj"]}, pixels)
    np.testing.assert_allclose(out, np.asarray(conv).reshape(2, -1, width), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="not a multiple of patch_size 7"):
        module.apply({"params": params}, pixels[:, :20])


def test_sequences_padded_to_a_multiple_give_the_unpadded_actions_and_gradients(monkeypatch):
    # sequence_multiple pads each tower's and the LLM's tokens once (cuDNN's default: 8); the padding must
    # change neither the actions nor any gradient
    import dataclasses

    from svla_jax.models import SemanticVLA, loss_fn

    _, model_config, _, params, batch = tiny("semanticvla")
    assert model_config.token_multiple == 1  # auto on CPU: no padding
    runs = {}
    for multiple in (1, 8):
        model = SemanticVLA(dataclasses.replace(model_config, sequence_multiple=multiple))
        actions = jax.jit(lambda p, b: model.apply({"params": p}, b))(params, batch)
        grads = jax.jit(jax.grad(lambda p, b: loss_fn(model, p, b, train=False)))(params, batch)
        runs[multiple] = actions, grads
    np.testing.assert_allclose(np.asarray(runs[8][0]), np.asarray(runs[1][0]), rtol=1e-5, atol=1e-6)
    flat = {jax.tree_util.keystr(path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(runs[1][1])}
    for path, leaf in jax.tree_util.tree_leaves_with_path(runs[8][1]):
        np.testing.assert_allclose(np.asarray(leaf), np.asarray(flat[jax.tree_util.keystr(path)]),
                                   rtol=1e-4, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    gpu_bf16 = dataclasses.replace(model_config, attention_impl="auto", dtype="bfloat16")
    assert gpu_bf16.token_multiple == 8 and dataclasses.replace(gpu_bf16, attention_impl="xla").token_multiple == 1
    with pytest.raises(ValueError, match="sequence_multiple=0 must be a positive int"):
        dataclasses.replace(model_config, sequence_multiple=0)


def test_a_cached_instruction_gives_the_same_actions_without_the_text_tower():
    # a control loop encodes the instruction once per episode and passes it back at every step
    from svla_jax.models import SemanticVLA

    _, model_config, model, params, batch = tiny("semanticvla")
    encode = jax.jit(lambda p, b: model.apply({"params": p}, b, method=SemanticVLA.encode_instruction))
    instruction = encode(params, batch)
    views = batch["images"].shape[0] * model_config.num_images
    assert instruction["text"].shape[0] == views and len(instruction["dino_film"]) == model_config.feature_block("dino") + 1
    reference = jax.jit(lambda p, b: model.apply({"params": p}, b))(params, batch)
    without_text_tower = {k: v for k, v in params.items() if k != "siglip_text"}  # never read when cached
    cached = jax.jit(lambda p, b, i: model.apply({"params": p}, b, instruction=i))(without_text_tower, batch, instruction)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(reference), rtol=1e-6, atol=1e-6)
    one = jax.tree.map(lambda x: x[:1], instruction)
    with pytest.raises(ValueError, match="encode the instruction from a batch of the same size"):
        model.apply({"params": params}, batch, instruction=one)
