"""Deformation matrices and the Poisson decoder: round trips, derivatives, transforms, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from springjax import deformation as d
from springjax import mpfb


@pytest.fixture(scope="module")
def solver(template):
    return d.PoissonSolver(template)


def _body(template, name="macrodetails/universal-male-young-maxmuscle-maxweight", w=0.5):
    tg = mpfb.load_target(name)
    keep = tg.indices < template.n_vertices
    v = template.vertices.copy()
    v[tg.indices[keep]] += w * mpfb.DECIMETRE * tg.offsets[keep]
    return v


@pytest.fixture(scope="module")
def body(template):
    return _body(template)


def _centred(v):
    v = np.asarray(v, dtype=np.float64)
    return v - v.mean(axis=-2, keepdims=True)


def test_identity_on_template(template, solver):
    s = d.deformation_matrices(template, template.vertices)
    np.testing.assert_allclose(s, np.broadcast_to(np.eye(3), s.shape), atol=1e-12)
    y = solver(jnp.broadcast_to(jnp.eye(3), (template.n_faces, 3, 3)))
    np.testing.assert_allclose(y, template.vertices, atol=1e-10)


def test_uniform_scale_gives_scaled_identity(template):
    s = d.deformation_matrices(template, 1.1 * template.vertices)
    np.testing.assert_allclose(s, np.broadcast_to(1.1 * np.eye(3), s.shape), atol=1e-10)


def test_matrices_map_template_edges(template, body):
    s = np.asarray(d.deformation_matrices(template, body))
    f = template.faces
    e_t = template.vertices[f[:, 1]] - template.vertices[f[:, 0]]
    e_b = body[f[:, 1]] - body[f[:, 0]]
    np.testing.assert_allclose(np.einsum("fij,fj->fi", s, e_t), e_b, atol=1e-12)


def test_round_trip_float64_and_float32(template, solver, body):
    s = d.deformation_matrices(template, body)
    y = solver(s)
    assert np.abs(_centred(y) - _centred(body)).max() < 1e-6
    np.testing.assert_allclose(np.asarray(y).mean(0), template.vertices.mean(0), atol=1e-12)
    y32 = solver(s.astype(jnp.float32))
    assert y32.dtype == jnp.float32
    assert np.abs(_centred(y32) - _centred(body)).max() < 1e-4


def test_backends_agree(template, body):
    s = d.deformation_matrices(template, body)
    ref = np.asarray(d.PoissonSolver(template, backend="superlu")(s))
    cg = d.PoissonSolver(template, method="cg", cg_tol=1e-12)
    np.testing.assert_allclose(cg(s), ref, atol=1e-6)
    try:
        chol = d.PoissonSolver(template, backend="cholmod")
    except ImportError:
        pytest.skip("scikit-sparse (CHOLMOD) is not installed")
    np.testing.assert_allclose(chol(s), ref, atol=1e-9)


def test_centroid_argument(template, solver, body):
    s = d.deformation_matrices(template, body)
    y = solver(s, centroid=jnp.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(np.asarray(y).mean(0), [1.0, 2.0, 3.0], atol=1e-12)


def test_batched_equals_unbatched_and_vmap(template, solver, body):
    s1 = d.deformation_matrices(template, body)
    s2 = d.deformation_matrices(template, template.vertices * 0.95)
    batch = jnp.stack([s1, s2])
    yb = solver(batch)
    yv = jax.vmap(solver)(batch)
    for i, s in enumerate((s1, s2)):
        np.testing.assert_allclose(yb[i], solver(s), atol=1e-12)
        np.testing.assert_allclose(yv[i], solver(s), atol=1e-12)
    vb = d.deformation_matrices(template, jnp.stack([body, body]))
    np.testing.assert_allclose(vb[1], s1, atol=1e-14)


def test_jit(template, solver, body):
    s = d.deformation_matrices(template, body)
    np.testing.assert_allclose(jax.jit(lambda m: solver(m))(s), solver(s), atol=1e-12)
    enc = jax.jit(lambda v: d.deformation_matrices(template, v))
    np.testing.assert_allclose(enc(jnp.asarray(body)), s, atol=1e-12)
    # The solve goes through springjax's host-call primitive, not pure_callback's slower path
    # (a JAX upgrade that removed its hook would silently fall back: this catches it).
    assert "springjax_host_call" in str(jax.make_jaxpr(lambda m: solver(m))(s))
    # Under vmap with an unbatched centroid (broadcast by the batching rule) and in float32.
    two = jnp.stack([s, s]).astype(jnp.float32)
    yv = jax.jit(jax.vmap(lambda m: solver(m, centroid=jnp.ones(3, jnp.float32))))(two)
    assert yv.dtype == jnp.float32
    np.testing.assert_allclose(yv[1], solver(s, centroid=jnp.ones(3)), atol=1e-4)


def test_gradients_match_finite_differences(template, solver, body):
    s = d.deformation_matrices(template, body)
    w = jnp.asarray(np.random.default_rng(0).normal(size=(template.n_vertices, 3)))

    def loss(m):
        return jnp.sum(w * solver(m) ** 2)

    g = jax.grad(loss)(s)
    direction = jnp.asarray(np.random.default_rng(1).normal(size=s.shape))
    eps = 1e-5
    fd = (loss(s + eps * direction) - loss(s - eps * direction)) / (2 * eps)
    np.testing.assert_allclose(jnp.sum(g * direction), fd, rtol=1e-6)
    # Forward mode against the same differences.
    _, tangent = jax.jvp(solver, (s,), (direction,))
    fd_y = (solver(s + eps * direction) - solver(s - eps * direction)) / (2 * eps)
    np.testing.assert_allclose(tangent, fd_y, atol=1e-7)
    # Gradient through the encoder too (vertices -> S -> vertices is the identity up to translation).
    gv = jax.grad(lambda v: jnp.sum(w * solver(d.deformation_matrices(template, v, check=False))))(jnp.asarray(body))
    np.testing.assert_allclose(gv, w - w.mean(0), atol=1e-8)


def test_grad_under_jit_and_vmap(template, solver, body):
    s = d.deformation_matrices(template, body)
    batch = jnp.stack([s, s * 1.01])
    g = jax.jit(jax.vmap(jax.grad(lambda m: jnp.sum(solver(m) ** 2))))(batch)
    g0 = jax.grad(lambda m: jnp.sum(solver(m) ** 2))(s)
    np.testing.assert_allclose(g[0], g0, atol=1e-10)


def test_collapse_linear_equals_solver(template, solver, body):
    rng = np.random.default_rng(0)
    base = d.deformation_matrices(template, body)
    basis = jnp.asarray(rng.normal(scale=0.01, size=(4, template.n_faces, 3, 3)))
    bt, c = d.collapse_linear(solver, basis, base)
    assert bt.shape == (4, 3 * template.n_vertices) and c.shape == (3 * template.n_vertices,)
    f = jnp.asarray(rng.normal(size=(3, 4)))
    direct = solver(base + jnp.tensordot(f, basis, axes=1))
    np.testing.assert_allclose(d.evaluate_collapsed(bt, c, f), direct, atol=1e-10)
    np.testing.assert_allclose(d.evaluate_collapsed(bt, c, f[0]), direct[0], atol=1e-10)
    g = jax.grad(lambda p: jnp.sum(d.evaluate_collapsed(bt, c, p) ** 2))(f[0])
    assert g.shape == (4,)
    with pytest.raises(ValueError, match="must end in 4 parameters"):
        d.evaluate_collapsed(bt, c, f[:, :3])
    with pytest.raises(ValueError, match="offset must have shape"):
        d.evaluate_collapsed(bt, c[:-3], f)


def test_reconstruct_one_shot(template, body):
    s = d.deformation_matrices(template, body)
    np.testing.assert_allclose(_centred(d.reconstruct(template, s)), _centred(body), atol=1e-6)


def test_bad_inputs(template, solver, body):
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 13380, 3\)"):
        d.deformation_matrices(template, body[:100])
    bad = body.copy()
    bad[5, 0] = np.nan
    with pytest.raises(ValueError, match="NaN or Inf"):
        d.deformation_matrices(template, bad)
    squashed = body.copy()
    f0 = template.faces[100]
    squashed[f0[2]] = squashed[f0[0]]  # collapse one triangle (and its neighbours)
    with pytest.raises(ValueError, match="degenerate triangles"):
        d.deformation_matrices(template, squashed)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 26756, 3, 3\)"):
        solver(jnp.zeros((10, 3, 3)))
    s = d.deformation_matrices(template, body)
    with pytest.raises(ValueError, match="NaN or Inf"):
        solver(s.at[0, 0, 0].set(jnp.inf))
    with pytest.raises(Exception, match="NaN or Inf"):
        jax.jit(lambda m: solver(m))(s.at[0, 0, 0].set(jnp.nan)).block_until_ready()
    with pytest.raises(ValueError, match="method must be"):
        d.PoissonSolver(template, method="magic")


def test_flipped_triangles_are_caught(template):
    # MakeHuman's most extreme corner (max muscle, max weight) folds the armpit over.
    folded = _body(template, w=1.0)
    with pytest.raises(ValueError, match="flipped triangles"):
        d.deformation_matrices(template, folded)
    # Asked for explicitly, the fold is still encoded faithfully: the round trip holds.
    s = d.deformation_matrices(template, folded, check=False)
    assert np.abs(_centred(d.reconstruct(template, s)) - _centred(folded)).max() < 1e-6
