"""svla_jax.sim.symmetric_pinv against NumPy's float64 pseudo-inverse, and OSC's torques with it against
the same torques through jnp.linalg.pinv (the SVD it replaces)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from svla_jax.sim import osc
from svla_jax.sim.symmetric_pinv import eigh, symmetric_pinv


def _psd(rng, n, count, cond, rank=None):
    q = np.linalg.qr(rng.normal(size=(count, n, n)))[0]
    w = np.logspace(0, -np.log10(cond), n) * rng.uniform(0.1, 10, size=(count, 1))
    if rank is not None:
        w[:, rank:] = 0.0
    return np.einsum("bij,bj,bkj->bik", q, w, q)


@pytest.mark.parametrize("n, cond, rank", [(6, 1e2, None), (6, 1e4, None), (6, 1e2, 4), (3, 1e3, None), (3, 10, 2)])
def test_pinv_matches_numpy(n, cond, rank):
    rng = np.random.default_rng(n + int(cond) + (rank or 0))
    matrices = _psd(rng, n, 64, cond, rank)
    ours = np.asarray(jax.jit(jax.vmap(symmetric_pinv))(jnp.asarray(matrices, jnp.float32)), np.float64)
    rcond = 10 * n * np.finfo(np.float32).eps  # jnp.linalg.pinv's default cutoff in float32
    reference = np.linalg.pinv(matrices, rcond=rcond, hermitian=True)
    scale = np.abs(reference).max(axis=(1, 2), keepdims=True)
    # float32 round-off grows with the condition number, as for jnp.linalg.pinv (checked alongside)
    tolerance = 50 * np.finfo(np.float32).eps * cond
    assert np.abs(ours - reference).max() <= tolerance * scale.max()
    assert (np.abs(ours - reference) / scale).max() <= tolerance
    svd_based = np.asarray(jax.vmap(jnp.linalg.pinv)(jnp.asarray(matrices, jnp.float32)), np.float64)
    assert (np.abs(svd_based - reference) / scale).max() <= tolerance


def test_eigh_reconstructs_and_reads_the_upper_triangle():
    rng = np.random.default_rng(0)
    symmetric = _psd(rng, 6, 1, 1e3)[0] - 0.5 * np.eye(6)  # indefinite
    lower_garbage = np.triu(symmetric) + np.tril(rng.normal(size=(6, 6)), -1)
    w, v = (np.asarray(x, np.float64) for x in eigh(jnp.asarray(lower_garbage, jnp.float32)))
    np.testing.assert_allclose(v @ np.diag(w) @ v.T, symmetric, atol=2e-5)
    np.testing.assert_allclose(v.T @ v, np.eye(6), atol=2e-6)
    np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(symmetric), atol=2e-5)
    assert np.all(np.asarray(symmetric_pinv(jnp.zeros((3, 3)))) == 0.0)  # no division by zero
    with pytest.raises(ValueError, match="one square matrix"):
        eigh(jnp.zeros((2, 3, 3)))


def test_osc_torques_equal_the_svd_pinv_formula():
    rng = np.random.default_rng(1)
    n = 7
    params = osc.OSCParams(kp=jnp.full(6, 150.0), kd=jnp.full(6, 2 * np.sqrt(150.0)), input_min=-jnp.ones(6),
                           input_max=jnp.ones(6), output_min=-jnp.ones(6), output_max=jnp.ones(6),
                           torque_min=jnp.full(n, -80.0), torque_max=jnp.full(n, 80.0),
                           initial_joint=jnp.asarray(rng.normal(size=n), jnp.float32), uncouple_pos_ori=True)
    root = rng.normal(size=(n, n))
    mass = jnp.asarray(root @ root.T / n + 0.5 * np.eye(n), jnp.float32)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)  # noqa: E731
    rotation = jnp.asarray(np.linalg.qr(rng.normal(size=(3, 3)))[0], jnp.float32)
    args = (f(3), rotation, f(3), jnp.eye(3), f(3), f(3), f(3, n), f(3, n), mass, f(n), f(n), f(n))
    ours = osc.torques(params, *args)

    def svd_formula(p, goal_pos, goal_ori, ee_pos, ee_mat, ee_vel, ee_angvel, jac_pos, jac_ori, mass, bias,
                    joint_pos, joint_vel):  # the controller as written before symmetric_pinv
        force = (goal_pos - ee_pos) * p.kp[:3] - ee_vel * p.kd[:3]
        torque = osc.orientation_error(goal_ori, ee_mat) * p.kp[3:] - ee_angvel * p.kd[3:]
        jac = jnp.concatenate([jac_pos, jac_ori], 0)
        mass_inv = jnp.linalg.inv(mass)
        lambda_full = jnp.linalg.pinv(jac @ mass_inv @ jac.T)
        wrench = jnp.concatenate([jnp.linalg.pinv(jac_pos @ mass_inv @ jac_pos.T) @ force,
                                  jnp.linalg.pinv(jac_ori @ mass_inv @ jac_ori.T) @ torque])
        nullspace = jnp.eye(n) - mass_inv @ jac.T @ lambda_full @ jac
        posture = mass @ (osc.NULLSPACE_KP * (p.initial_joint - joint_pos) - 2.0 * jnp.sqrt(osc.NULLSPACE_KP) * joint_vel)
        return jnp.clip(jac.T @ wrench + bias + nullspace.T @ posture, p.torque_min, p.torque_max)

    expected = svd_formula(params, *args)
    assert np.sum(np.abs(np.asarray(expected)) < 80.0) >= 4  # mostly unclipped: the formula is what is compared
    np.testing.assert_allclose(np.asarray(ours), np.asarray(expected), rtol=1e-3, atol=1e-3 * float(jnp.abs(expected).max()))
