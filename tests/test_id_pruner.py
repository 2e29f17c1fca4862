"""ID-Pruner selection against an independent NumPy implementation of SPEC section 1's formulas."""
import jax
import jax.numpy as jnp
import numpy as np

from svla_jax.models.id_pruner import select, similarity, topk_sorted


def numpy_id_pruner(patches, text, text_mask, num_lv, num_vl):
    """Straight from SPEC: cosine S with padded columns -1; LV: mean over text, top-k, ascending;
    VL: per text token softmax over patches, weighted sum; keep top text tokens by mean over patches."""
    p = patches / np.linalg.norm(patches, axis=-1, keepdims=True)
    t = text / np.linalg.norm(text, axis=-1, keepdims=True)
    out = {"lv": [], "vl": [], "lv_idx": [], "vl_idx": []}
    for b in range(patches.shape[0]):
        s = p[b] @ t[b].T
        s[:, ~text_mask[b]] = -1.0
        lv_idx = np.sort(np.argsort(-s.mean(axis=1), kind="stable")[:num_lv])
        vl_idx = np.sort(np.argsort(-s.mean(axis=0), kind="stable")[:num_vl])
        weights = np.exp(s - s.max(axis=0))
        weights /= weights.sum(axis=0)
        out["lv"].append(patches[b][lv_idx])
        out["vl"].append((weights[:, vl_idx].T @ patches[b]))
        out["lv_idx"].append(lv_idx)
        out["vl_idx"].append(vl_idx)
    return {k: np.stack(v) for k, v in out.items()}


def test_matches_numpy_on_random_inputs():
    rng = np.random.default_rng(0)
    for trial in range(5):
        batch, n, m, d = 3, 49, 9, 16
        patches = rng.normal(size=(batch, n, d)).astype(np.float32)
        text = rng.normal(size=(batch, m, d)).astype(np.float32)
        text_mask = np.ones((batch, m), bool)
        text_mask[0, 6:] = False
        text_mask[2, 3:] = False
        ours = jax.jit(lambda p, t, k: select(p, similarity(p, t, k), 8, 3))(patches, text, text_mask)
        ref = numpy_id_pruner(patches, text, text_mask, 8, 3)
        np.testing.assert_array_equal(np.asarray(ours["lv_indices"]), ref["lv_idx"])
        np.testing.assert_array_equal(np.asarray(ours["vl_indices"]), ref["vl_idx"])
        np.testing.assert_allclose(np.asarray(ours["lv_tokens"]), ref["lv"], atol=1e-6)
        np.testing.assert_allclose(np.asarray(ours["vl_tokens"]), ref["vl"], atol=1e-5)
        # padded text tokens are never chosen while enough real ones exist
        assert (np.asarray(ours["vl_indices"])[2] < 3).all()


def test_topk_keeps_ascending_spatial_order():
    scores = jnp.array([[0.1, 0.9, 0.3, 0.8, 0.5, 0.0]])
    np.testing.assert_array_equal(np.asarray(topk_sorted(scores, 3)), [[1, 3, 4]])
    random_scores = jax.random.normal(jax.random.PRNGKey(0), (4, 256))
    indices = np.asarray(topk_sorted(random_scores, 32))
    assert (np.diff(indices, axis=1) > 0).all()
    top = np.sort(np.argsort(-np.asarray(random_scores), axis=1)[:, :32], axis=1)
    np.testing.assert_array_equal(indices, top)
