"""The skeleton (joints of any body) and posing by linear blend skinning, with its inverse."""

import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import springjax as sj
from springjax import deformation, mpfb
from springjax import pose as P
from springjax.deformation import solver_for
from springjax.skeleton import PARENT, Skeleton, load_skeleton, rig_joints, skeleton_for
from springjax.template import PART_NAMES


@pytest.fixture(scope="module")
def skeleton():
    return load_skeleton()


@pytest.fixture(scope="module")
def bodies():
    return sj.sample_population(4, seed=21).vertices.astype(np.float64)


def _random_pose(seed, scale=0.4):
    rng = np.random.default_rng(seed)
    pose = np.zeros((17, 3))
    pose[:16] = rng.normal(scale=scale, size=(16, 3))
    pose[16] = rng.normal(scale=0.2, size=3)
    return jnp.asarray(pose)


def test_the_tree_is_rooted_at_the_lower_torso_and_reaches_every_part(skeleton):
    assert skeleton.part_names == PART_NAMES and skeleton.part_names[skeleton.root] == "lower_torso"
    assert sorted(skeleton.order) == list(range(16))
    position = {k: i for i, k in enumerate(skeleton.order)}
    for k, p in enumerate(skeleton.parents):
        assert p < 0 or position[p] < position[k]  # parents first
        assert (p < 0) == (PARENT[PART_NAMES[k]] is None)


def test_template_joints_are_the_rigs_and_the_regressor_is_convex(skeleton, template):
    w = skeleton.regressor.toarray()
    assert (w >= 0).all() and np.allclose(w.sum(axis=1), 1.0)
    # Each joint reads vertices of its own part and its parent's only.
    for k, row in enumerate(w):
        parts = set(np.asarray(template.vertex_parts)[np.flatnonzero(row)])
        assert parts <= {k, skeleton.parents[k]} - {-1}, PART_NAMES[k]
    rig = rig_joints(template)
    for k, n in enumerate(PART_NAMES):
        assert np.linalg.norm(skeleton.template_joints[k] - rig[n]) < 1e-5, n


def test_joints_lie_inside_every_body_and_are_mirror_symmetric(skeleton, template, bodies):
    faces = np.asarray(template.faces, np.int64)
    for v in [np.asarray(template.vertices), *bodies]:
        j = np.asarray(skeleton.joints(v))
        inside = igl.winding_number(np.asarray(v, np.float64), faces, j.astype(np.float64))
        assert (inside > 0.5).all(), [n for n, x in zip(PART_NAMES, inside, strict=True) if x <= 0.5]
    j = np.asarray(skeleton.joints(np.asarray(template.vertices)))
    for k, n in enumerate(PART_NAMES):
        if n.endswith("_l"):
            mirror = j[PART_NAMES.index(n[:-2] + "_r")]
            assert np.allclose(j[k], mirror * [-1, 1, 1], atol=2e-3), n
        elif not n.endswith("_r"):
            assert abs(j[k, 0]) < 2e-3, n  # on the mid-sagittal plane


def test_joints_move_with_the_body(skeleton, bodies):
    v = jnp.asarray(bodies[0])
    r = P.rodrigues(jnp.array([0.3, -1.1, 0.5]))
    moved = 1.3 * v @ r.T + jnp.array([0.4, -0.2, 2.0])
    expected = 1.3 * skeleton.joints(v) @ r.T + jnp.array([0.4, -0.2, 2.0])
    np.testing.assert_allclose(skeleton.joints(moved), expected, atol=1e-9)
    # Reshaping moves them: two population bodies' knees are centimetres apart.
    knee = PART_NAMES.index("calf_l")
    assert np.linalg.norm(skeleton.joints(bodies[0])[knee] - skeleton.joints(bodies[1])[knee]) > 1e-3


def test_rodrigues_is_a_rotation_and_smooth_at_zero():
    theta = jnp.asarray(np.random.default_rng(1).normal(size=(5, 3)))
    r = P.rodrigues(theta)
    np.testing.assert_allclose(r @ jnp.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(jnp.linalg.det(r), 1.0, atol=1e-12)
    # The axis is fixed and the angle is the vector's length.
    np.testing.assert_allclose(jnp.einsum("kij,kj->ki", r, theta), theta, atol=1e-12)
    g = jax.jacfwd(lambda t: P.rodrigues(t))(jnp.zeros(3))
    assert bool(jnp.isfinite(g).all())
    np.testing.assert_allclose(g[:, :, 2], [[0, -1, 0], [1, 0, 0], [0, 0, 0]], atol=1e-12)  # d R / d θ_z = [e_z]×


def test_zero_pose_is_the_rest_body_and_a_root_pose_is_rigid(skeleton, bodies):
    v = jnp.asarray(bodies[0])
    np.testing.assert_allclose(P.lbs(skeleton, v, jnp.zeros((17, 3))), v, atol=1e-12)
    pose = jnp.zeros((17, 3)).at[3].set(jnp.array([0.2, 1.0, -0.3])).at[16].set(jnp.array([1.0, 0.5, 0.0]))
    r, j = P.rodrigues(pose[3]), skeleton.joints(v)[3]
    np.testing.assert_allclose(P.lbs(skeleton, v, pose), (v - j) @ r.T + j + pose[16], atol=1e-12)


def test_a_bent_elbow_moves_only_what_the_forearm_and_hand_weigh(skeleton, bodies):
    v = jnp.asarray(bodies[1])
    pose = jnp.zeros((17, 3)).at[PART_NAMES.index("forearm_l")].set(jnp.array([0.0, 0.0, 1.2]))
    moved = np.linalg.norm(np.asarray(P.lbs(skeleton, v, pose) - v), axis=1) > 1e-9
    w = skeleton.skin_weights
    carried = w[:, PART_NAMES.index("forearm_l")] + w[:, PART_NAMES.index("hand_l")] > 0
    assert moved.any() and not (moved & ~carried).any()
    # Far from the elbow the forearm moves rigidly: its edge lengths are kept.
    rigid = np.flatnonzero(w[:, PART_NAMES.index("hand_l")] > 0.999)
    posed = np.asarray(P.lbs(skeleton, v, pose))
    d0 = np.linalg.norm(np.asarray(v)[rigid[1:]] - np.asarray(v)[rigid[:-1]], axis=1)
    d1 = np.linalg.norm(posed[rigid[1:]] - posed[rigid[:-1]], axis=1)
    np.testing.assert_allclose(d1, d0, atol=1e-12)


def test_sparse_skinning_equals_the_dense_weights(skeleton, bodies):
    parts, weights = skeleton.skin_slots
    assert parts.shape == weights.shape == (13380, 4)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-12)
    v = jnp.asarray(bodies[:2])
    poses = jnp.stack([_random_pose(11), _random_pose(12)])
    a, b = P.forward_kinematics(skeleton, poses, skeleton.joints(v))
    per_part = jnp.einsum("nkij,nvj->nkvi", a, v) + b[:, :, None, :]  # every part's motion of every vertex
    dense = jnp.einsum("vk,nkvi->nvi", jnp.asarray(skeleton.skin_weights), per_part)
    np.testing.assert_allclose(P.lbs(skeleton, v, poses), dense, atol=1e-12)
    rows = jnp.asarray([0, 5000, 13379])
    np.testing.assert_allclose(
        P.lbs(skeleton, v[:, rows], poses, skeleton.joints(v), rows=rows), dense[:, rows], atol=1e-12
    )


def test_pose_then_unpose_returns_the_rest_body(skeleton, bodies):
    v = jnp.asarray(bodies[2])
    pose = _random_pose(3)
    posed = P.lbs(skeleton, v, pose)
    np.testing.assert_allclose(P.unpose(skeleton, posed, pose), v, atol=1e-6)
    np.testing.assert_allclose(P.unpose(skeleton, posed, pose, joints=skeleton.joints(v)), v, atol=1e-10)
    # Batched: one pose per body.
    vs, poses = jnp.asarray(bodies[:2]), jnp.stack([pose, _random_pose(4)])
    back = jax.jit(lambda x, p: P.unpose(skeleton, P.lbs(skeleton, x, p), p))(vs, poses)
    np.testing.assert_allclose(back, vs, atol=1e-6)


def test_posing_is_differentiable_in_the_pose(skeleton, bodies):
    v = jnp.asarray(bodies[0])
    pose = _random_pose(5, scale=0.3)
    direction = _random_pose(6)

    def f(p):
        return jnp.sum(P.lbs(skeleton, v, p)[::97] ** 2)

    _, tangent = jax.jvp(f, (pose,), (direction,))
    eps = 1e-6
    fd = (f(pose + eps * direction) - f(pose - eps * direction)) / (2 * eps)
    assert float(tangent) == pytest.approx(float(fd), rel=1e-6)
    assert bool(jnp.isfinite(jax.grad(f)(jnp.zeros((17, 3)))).all())


def test_model_generate_with_a_pose(small_model):
    f = small_model.mean_parameters
    rest = small_model.generate(f)
    # Equal to float32 round-off (the skinning weights sum to 1 within it).
    np.testing.assert_allclose(small_model.generate(f, pose=jnp.zeros((17, 3), rest.dtype)), rest, rtol=0, atol=1e-6)
    pose = _random_pose(7).astype(rest.dtype)
    posed = jax.jit(lambda f, p: small_model.generate(f, pose=p))(f, pose)
    np.testing.assert_allclose(small_model.unpose(posed, pose), rest, atol=1e-4)
    np.testing.assert_allclose(small_model.joints(rest), load_skeleton().joints(rest), atol=1e-6)
    # Batched and differentiable in f and pose together.
    fs = jnp.stack([f, f + 0.01])
    poses = jnp.stack([pose, -pose])
    mapped = jax.vmap(lambda a, p: small_model.generate(a, pose=p))(fs, poses)
    assert mapped.shape == (2, 13380, 3)
    # The batch takes its joints from the parameters (the decoder is affine): the same bodies.
    batched = small_model.generate(fs, pose=poses)
    np.testing.assert_allclose(batched, mapped, atol=1e-5)
    rests = small_model.generate(fs)
    np.testing.assert_allclose(batched, P.lbs(load_skeleton(), rests, poses), atol=1e-5)

    def g(a, p):
        return jnp.sum(small_model.generate(a, pose=p)[::211])

    ga, gp = jax.grad(g, argnums=(0, 1))(f, pose)
    assert bool(jnp.isfinite(ga).all() and jnp.isfinite(gp).all()) and float(jnp.abs(gp).max()) > 0
    with pytest.raises((ValueError, TypeError)):  # TypeError: the suite's run-time shape checks
        small_model.generate(f, pose=jnp.zeros((16, 3), rest.dtype))
    with pytest.raises(ValueError, match="poser"):
        small_model.generate(f, pose=pose, poser="smpl")
    # The SCAPE poser, batched and under jit (its solver is first set up inside the trace).
    deformation._cached_solver.cache_clear()
    both = jax.jit(lambda a, p: small_model.generate(a, pose=p, poser="scape"))(fs, poses)
    assert both.shape == (2, 13380, 3) and bool(jnp.isfinite(both).all())


def test_the_scape_poser_turns_each_part_and_glues_the_joints(skeleton, template, bodies):
    solver = solver_for(template)
    v = jnp.asarray(bodies[3])
    np.testing.assert_allclose(P.scape(skeleton, template, solver, v, jnp.zeros((17, 3))), v, atol=1e-9)
    theta = jnp.asarray(P.example_pose("walk", template.part_names))
    y = np.asarray(P.scape(skeleton, template, solver, v, theta))
    # Far from any joint a part moves rigidly: the edges its rotation alone carries keep their length.
    w = skeleton.skin_weights
    e = np.asarray(template.edges)
    hand = template.part_index("hand_r")
    rigid = (w[e[:, 0], hand] == 1) & (w[e[:, 1], hand] == 1)
    x = np.asarray(v)
    l0, l1 = (np.linalg.norm(p[e[rigid, 0]] - p[e[rigid, 1]], axis=1) for p in (x, y))
    assert np.abs(l1 / l0 - 1).max() < 0.02
    # The pose is differentiable through the Poisson solve.
    direction = _random_pose(8)

    def f(p):
        return jnp.sum(P.scape(skeleton, template, solver, v, p)[::97] ** 2)

    _, tangent = jax.jvp(f, (theta,), (direction,))
    eps = 1e-6
    fd = (f(theta + eps * direction) - f(theta - eps * direction)) / (2 * eps)
    assert float(tangent) == pytest.approx(float(fd), rel=1e-6)


def test_pose_correctives_learnt_from_posed_bodies_explain_held_out_poses(skeleton, template, bodies):
    solver = solver_for(template)
    v = jnp.asarray(bodies[0])
    rng = np.random.default_rng(9)
    poses = np.zeros((16, 17, 3))
    poses[:, :16] = rng.normal(scale=0.3, size=(16, 16, 3))
    poses[:, 3] = 0
    poses = jnp.asarray(poses)
    # Bodies posed by skinning: their pose-dependent deformation is what the learner must find.
    meshes = jax.vmap(lambda p: P.lbs(skeleton, v, p))(poses)
    q = P.learn_pose_correctives(skeleton, template, v, meshes[:12], poses[:12])
    assert q.coefficients.shape == (template.n_faces, 9, 3 * P.MAX_ADJACENT + 1)
    none = P.PoseCorrectives(np.zeros_like(q.coefficients), q.rows)
    np.testing.assert_allclose(none(poses[0]), np.broadcast_to(np.eye(3), (template.n_faces, 3, 3)))

    def error(p, y, c):
        return float(jnp.linalg.norm(P.scape(skeleton, template, solver, v, p, correctives=c) - y, axis=1).mean())

    plain = np.mean([error(p, y, None) for p, y in zip(poses[12:], meshes[12:], strict=True)])
    learnt = np.mean([error(p, y, q) for p, y in zip(poses[12:], meshes[12:], strict=True)])
    assert learnt < 0.4 * plain, (plain, learnt)
    with pytest.raises(ValueError, match="must match"):
        P.learn_pose_correctives(skeleton, template, v, meshes[:3], poses[:2])


def test_both_posers_are_differentiable_in_the_body(skeleton, template, bodies):
    # generate is linear in f, so with these the posed body's derivative in f is checked too.
    solver = solver_for(template)
    v = jnp.asarray(bodies[1])
    theta = jnp.asarray(P.example_pose("wave", template.part_names))
    direction = jnp.asarray(np.random.default_rng(10).normal(scale=1e-2, size=v.shape))
    for poser in (
        lambda x: P.lbs(skeleton, x, theta),
        lambda x: P.scape(skeleton, template, solver, x, theta),
    ):

        def f(x, poser=poser):
            return jnp.sum(poser(x)[::89] ** 2)

        _, tangent = jax.jvp(f, (v,), (direction,))
        eps = 1e-6
        fd = (f(v + eps * direction) - f(v - eps * direction)) / (2 * eps)
        assert float(tangent) == pytest.approx(float(fd), rel=1e-6)


def test_the_stored_joint_regressor_is_the_one_built_from_the_rig(template):
    """load_skeleton reads its regressor from the cache folder; it is the rig's, to rounding.

    The weights come from a bounded least-squares solve (BVLS), whose last bits vary between
    processes with the BLAS's threading (5e-14 seen), so the values are compared to 1e-12 and
    the vertices each joint reads exactly."""
    built = Skeleton(template, rig_joints(template), mpfb.load_skin_weights())
    stored = skeleton_for(template)
    b, s = built.regressor.tocsr(), stored.regressor.tocsr()
    b.sort_indices()
    s.sort_indices()
    np.testing.assert_array_equal(b.indptr, s.indptr)
    np.testing.assert_array_equal(b.indices, s.indices)
    np.testing.assert_allclose(b.data, s.data, rtol=0, atol=1e-12)
    np.testing.assert_allclose(built.template_joints, stored.template_joints, rtol=0, atol=1e-12)
