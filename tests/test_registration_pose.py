"""The markerless start of registration: orientation from the points, standing poses, posed and
oriented simulated scans, and whole markerless registrations of posed scans against the truth."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from jax.flatten_util import ravel_pytree
from scipy.spatial import cKDTree

from springjax import registration, registration_pose
from springjax.population import sample_population
from springjax.pose import forward_kinematics, lbs
from springjax.pose_sampling import STANDING_RANGES, sample_standing_poses, standing_angles
from springjax.registration import register
from springjax.registration_pose import _direction, orient
from springjax.scans import ScanSettings, simulate_scan
from springjax.skeleton import load_skeleton
from springjax.template import load_template


@pytest.fixture(scope="module")
def skeleton():
    return load_skeleton()


@pytest.fixture(scope="module")
def body():
    return np.asarray(sample_population(1, seed=4243).vertices[0])  # not a training body


def _posed_joints(skeleton, pose) -> np.ndarray:
    """The template's joints in ``pose``: each joint moves with its parent part."""
    rest = jnp.asarray(skeleton.template_joints)
    a, b = (np.asarray(x) for x in forward_kinematics(skeleton, jnp.asarray(pose), rest))
    j = np.asarray(rest)
    return np.stack([a[p] @ j[k] + b[p] if p >= 0 else j[k] for k, p in enumerate(skeleton.parents)])


def _angle_between(r1, r2) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r1.T @ r2) - 1) / 2, -1, 1))))


def test_standing_poses_have_the_anatomical_angles_drawn(skeleton):
    """With the turns of the trunk off, the angles read back from the posed joints are the
    drawn ones: each within its range, both sides drawn independently."""
    no_turns = {"torso_twist": (0.0, 0.0), "head_turn": (0.0, 0.0)}
    poses = sample_standing_poses(40, skeleton=skeleton, seed=1, ranges=no_turns)
    assert poses.shape == (40, 17, 3) and np.all(poses[:, skeleton.root] == 0) and np.all(poses[:, 16] == 0)
    for pose in poses[:10]:
        posed = _posed_joints(skeleton, pose)
        angles = standing_angles(skeleton, posed)
        for name, value in angles.items():
            lo, hi = STANDING_RANGES[name[:-2]]
            assert lo - 0.5 <= value <= hi + 0.5, (name, value)
    rest_angles = standing_angles(skeleton, skeleton.template_joints)
    assert abs(float(rest_angles["shoulder_abduction_l"]) - float(rest_angles["shoulder_abduction_r"])) < 0.1
    with pytest.raises(ValueError, match="unknown angle"):
        sample_standing_poses(2, skeleton=skeleton, ranges={"wrist": (0.0, 1.0)})
    with pytest.raises(ValueError, match="low <= high"):
        sample_standing_poses(2, skeleton=skeleton, ranges={"knee_flexion": (10.0, 0.0)})


def test_lbs_of_some_rows_is_those_rows_of_lbs(skeleton, template):
    pose = sample_standing_poses(1, skeleton=skeleton, seed=2)[0]
    v = jnp.asarray(template.vertices)
    rows = np.array([5, 900, 4000, 13000])
    whole = lbs(skeleton, v, pose)
    part = lbs(skeleton, v[rows], pose, skeleton.joints(v), rows=rows)
    np.testing.assert_allclose(np.asarray(part), np.asarray(whole)[rows], atol=1e-6)
    with pytest.raises(ValueError, match="rest joints"):
        lbs(skeleton, v[rows], pose, rows=rows)


def test_simulated_scans_stand_posed_in_the_scanners_frame(body, skeleton, template):
    pose = sample_standing_poses(1, skeleton=skeleton, seed=3)[0]
    settings = ScanSettings(n_points=20_000, up="z", facing_deg=None, markers=False)
    scan = simulate_scan(body, seed=1, pose=pose, settings=settings)
    assert scan.markers == {} and scan.meta["posed"] and scan.meta["up"] == "z"
    assert np.argmax(np.ptp(scan.points, axis=0)) == 2  # Z is the long axis
    tr = scan.truth
    np.testing.assert_allclose(tr.rest_vertices, body, atol=1e-6)
    posed = np.asarray(lbs(skeleton, jnp.asarray(body), jnp.asarray(pose)))
    np.testing.assert_allclose(tr.source_vertices, posed, atol=1e-5)
    # every sample lies on the posed body moved into the scanner's frame (1 mm noise)
    moved = trimesh.Trimesh(posed @ tr.rotation.T + tr.translation, template.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point_naive(moved, scan.points[:200].astype(np.float64))
    assert np.median(dist) < 0.002
    with pytest.raises(ValueError, match="up must be"):
        ScanSettings(up="x")
    with pytest.raises(ValueError, match="pose must be"):
        simulate_scan(body, pose=np.full((17, 3), np.nan))


@pytest.mark.parametrize("up", ["y", "z"])
def test_orientation_is_found_from_the_points(body, skeleton, template, up):
    """Z-up or Y-up, any facing, in a standing pose: up within a few degrees, facing within
    the torso twist the sampler allows; a known up is used as given."""
    pose = sample_standing_poses(1, skeleton=skeleton, seed=4)[0]
    for facing in (0.0, 130.0, 250.0):
        settings = ScanSettings(n_points=20_000, up=up, facing_deg=facing, markers=False)
        scan = simulate_scan(body, seed=2, pose=pose, settings=settings)
        rot, _, info = orient(scan.points.astype(np.float64), template.vertices[::3])
        assert _angle_between(rot, scan.truth.rotation.T) < 25, (facing, info)
        assert np.degrees(np.arccos(np.clip((rot @ scan.truth.rotation)[1, 1], -1, 1))) < 8  # up itself
        rot2, _, _ = orient(scan.points.astype(np.float64), template.vertices[::3], up=up)
        np.testing.assert_allclose(rot2[1], _direction(up, "up"), atol=1e-9)


def test_a_scan_with_no_dominant_axis_cannot_be_oriented(template):
    rng = np.random.default_rng(0)
    ball = rng.normal(size=(5000, 3))
    ball = 0.5 * ball / np.linalg.norm(ball, axis=1, keepdims=True)
    with pytest.raises(ValueError, match="cannot tell which way"):
        orient(ball, template.vertices)
    with pytest.raises(ValueError, match="cannot tell which way"):
        register(template, ball + np.array([0.0, 0.5, 0.0]))
    for bad in ("w", "--z", (0.0, 0.0, 0.0), (1.0, np.nan, 0.0)):
        with pytest.raises(ValueError, match="up must be"):
            _direction(bad, "up")
    with pytest.raises(ValueError, match="parallel"):
        orient(ball, template.vertices, up="z", forward="-z")


@pytest.mark.slow
def test_markerless_registration_of_a_posed_turned_scan(template, small_model, body, skeleton):
    """No markers, Z up, a random facing, a standing pose: the registration finds the body, its
    pose poses the rest body onto the result, and the rest body is the true one."""
    pose = sample_standing_poses(1, skeleton=skeleton, seed=6)[0]
    settings = ScanSettings(n_points=60_000, up="z", facing_deg=None, markers=False)
    scan = simulate_scan(body, seed=4, pose=pose, settings=settings)
    res = register(template, scan, model=small_model)
    tr = scan.truth
    truth = tr.source_vertices.astype(np.float64) @ tr.rotation.T + tr.translation
    err = np.linalg.norm(res.vertices - truth, axis=1)
    assert res.success, res.message
    # a 50-body model fits a new body less well than the default 3,000-body one
    assert err.mean() < 0.008 and np.percentile(err, 95) < 0.025, (err.mean(), np.percentile(err, 95))
    again = np.asarray(lbs(skeleton, jnp.asarray(res.rest_vertices, jnp.float32), jnp.asarray(res.pose, jnp.float32)))
    np.testing.assert_allclose(again, res.vertices, atol=2e-5)
    d = res.rest_vertices - tr.rest_vertices
    assert np.median(np.linalg.norm(d - d.mean(0), axis=1)) < 0.012
    assert res.rest_vertices[:, 1].min() == pytest.approx(0.0, abs=1e-9)  # standing on the floor
    assert [s["stage"] for s in res.stats][:3] == ["scan", "orient", "pose"]


def test_scans_come_as_trimesh_objects_files_or_points_with_normals(body):
    scan = simulate_scan(body, seed=8, settings=ScanSettings(kind="mesh", markers=False))
    as_mesh = registration._as_scan(trimesh.Trimesh(scan.points, scan.faces, process=False))
    np.testing.assert_array_equal(as_mesh.faces, scan.faces)
    assert np.allclose(np.linalg.norm(as_mesh.normals, axis=1), 1.0, atol=1e-4)  # the mesh's own normals
    cloud = simulate_scan(body, seed=9, settings=ScanSettings(n_points=40_000, markers=False))
    as_cloud = registration._as_scan(trimesh.PointCloud(cloud.points))
    assert as_cloud.faces is None and not as_cloud.normals.any()  # estimated later
    with_normals = registration._as_scan(cloud.points, cloud.normals)
    np.testing.assert_allclose(with_normals.normals, cloud.normals)
    with pytest.raises(ValueError, match=r"trimesh\.Scene"):
        registration._as_scan(trimesh.Scene([trimesh.creation.box(), trimesh.creation.icosphere()]))
    with pytest.raises(ValueError, match="cannot read a scan from a dict"):
        registration._as_scan({"points": cloud.points})
    with pytest.raises(ValueError, match="normals must have"):
        registration._as_scan(cloud.points, cloud.normals[:10])


@pytest.mark.slow
def test_success_is_true_on_sparse_unwelded_and_degenerate_meshes(template, small_model, body):
    """An accurate registration is called one, whatever the mesh's bookkeeping: a sparse mesh
    (the template's own resolution, edges up to 2.5 cm) passed as a ``trimesh.Trimesh``, then the
    same mesh unwelded (every face its own corners) with faces that repeat a corner."""
    scan = simulate_scan(body, seed=10, settings=ScanSettings(kind="mesh", mesh_edge=0.05, markers=False))
    sparse = trimesh.Trimesh(scan.points, scan.faces, process=False)
    broken = trimesh.Trimesh(scan.points, np.concatenate([scan.faces, scan.faces[:50, [0, 0, 1]]]), process=False)
    broken.unmerge_vertices()
    truth = scan.truth.source_vertices.astype(np.float64) @ scan.truth.rotation.T + scan.truth.translation
    for name, m in (("sparse", sparse), ("unwelded and degenerate", broken)):
        res = register(template, m, model=small_model)
        err = np.linalg.norm(res.vertices - truth, axis=1)
        assert res.success, (name, res.message)
        assert err.mean() < 0.008, (name, err.mean())
        assert res.stats[0]["points_sampled_on_faces"] > 0


def test_arms_start_near_where_the_scan_holds_them(skeleton, template):
    """One arm hanging at the side, one raised to the horizontal: the search starts each from
    the candidate angle nearest the truth, where ICP from the rest pose's 40° would not reach."""
    ranges = {"shoulder_abduction": (12.0, 12.0), "elbow_flexion": (10.0, 10.0), "torso_twist": (0.0, 0.0),
              "head_turn": (0.0, 0.0), "hip_abduction": (6.5, 6.5), "knee_flexion": (7.7, 7.7)}  # fmt: skip
    pose = sample_standing_poses(1, skeleton=skeleton, seed=0, ranges=ranges)[0]
    raised = {**ranges, "shoulder_abduction": (85.0, 85.0)}
    right = sample_standing_poses(1, skeleton=skeleton, seed=0, ranges=raised)[0]
    pose[skeleton.part_names.index("upper_arm_r")] = right[skeleton.part_names.index("upper_arm_r")]
    v = template.vertices.astype(np.float64)
    scan = np.asarray(lbs(skeleton, jnp.asarray(v), jnp.asarray(pose)), np.float64)
    sub = registration_pose._subset(template, 2000, np.zeros(0, np.int64))
    found = registration_pose._search_arms(skeleton, v, sub, scan[::4], cKDTree(scan))
    start = np.zeros((17, 3))
    for row, theta in found.items():
        start[row] = theta
    angles = standing_angles(skeleton, _posed_joints(skeleton, start))
    assert abs(float(angles["shoulder_abduction_l"]) - 12.0) <= 10.0, angles
    assert abs(float(angles["shoulder_abduction_r"]) - 85.0) <= 10.0, angles


def test_a_scan_left_unexplained_is_not_a_success(template):
    """The registered body covers only part of the scan (a limb's worth of points lies 30 cm
    away): ``success`` is false however well the body itself lies on the scan."""
    x = template.vertices.astype(np.float64)
    n = template.vertex_normals
    eligible = np.ones(template.n_vertices, dtype=bool)
    settings = registration.RegistrationSettings()
    for extra, expect in ((0, ""), (1000, "a limb was put elsewhere")):
        p = np.concatenate([x, x[:extra] + np.array([0.0, 0.0, 0.3])])
        local = registration._PreparedScan(p, np.concatenate([n, n[:extra]]), np.zeros(len(p), bool), cKDTree(p))
        _, _, message = registration._diagnose(template, x, local, settings, eligible, 1.0)
        assert expect in message and bool(message) == bool(expect), message


def _jacobians(fn, x):
    """fn's Jacobian at the flat x as the solves materialise it (jit of jacfwd: one vmap over
    the tangents), and column by column from single JVPs, which no batching can miscompile."""
    jac = jax.jit(jax.jacfwd(fn))(x)
    jvp = jax.jit(lambda t: jax.jvp(fn, (x,), (t,))[1])
    return np.asarray(jac), np.stack([np.asarray(jvp(e)) for e in jnp.eye(len(x), dtype=x.dtype)], axis=1)


def test_the_solves_jacobians_equal_their_jvps(skeleton):
    # Sizes past those at which jaxlib 0.10.2 miscompiled Σ_c n_ic d_ic under jacfwd
    # (registration_pose.row_dot): the Gauss-Newton steps of stages 2 and 3 use these.
    rng = np.random.default_rng(0)
    n, k = 2500, 60
    f32 = jnp.float32

    def arr(*shape, scale=1.0):
        return jnp.asarray(rng.normal(scale=scale, size=shape), f32)

    normals = arr(n, 3)
    normals = normals / jnp.linalg.norm(normals, axis=1, keepdims=True)
    w = jnp.asarray(rng.uniform(size=n), f32)
    coarse = registration._CoarseTerms(
        arr(k, 3 * n, scale=0.01), arr(3 * n), jnp.ones(k, f32), jnp.zeros(3, f32), arr(n, 3), normals, w,
        jnp.arange(5), arr(5, 3), jnp.asarray(0.05, f32), jnp.asarray(1.0, f32), jnp.asarray(1e-6, f32),
    )  # fmt: skip
    u0 = (arr(k, scale=0.1), arr(3, scale=0.1), arr(3, scale=0.01))
    flat, unravel = ravel_pytree(u0)

    def coarse_fn(x):
        return jnp.concatenate([r.ravel() for r in registration._coarse_residuals(unravel(x), coarse)])

    jac, cols = _jacobians(coarse_fn, flat)
    np.testing.assert_allclose(jac, cols, atol=1e-5 * np.abs(cols).max())

    rows = np.sort(rng.choice(13380, size=n, replace=False))
    pose_terms = registration_pose._PoseTerms(
        arr(k, 3 * n, scale=0.01), jnp.asarray(load_template().vertices[rows].ravel(), f32),
        arr(k, 48, scale=0.01), jnp.asarray(np.asarray(skeleton.template_joints).ravel(), f32), jnp.ones(k, f32),
        arr(n, 3), normals, w / n, arr(n, 3), normals, jnp.asarray(rng.integers(0, n, n)), w / n,
        jnp.arange(4), arr(4, 3), jnp.asarray(0.05, f32), jnp.asarray(0.25, f32), jnp.asarray(1e-7, f32),
        jnp.full((16, 1), 1e-6, f32), jnp.zeros((16, 3), f32), arr(16, 3, scale=0.1),
        (jnp.zeros(k, f32), jnp.zeros((16, 3), f32), jnp.zeros(3, f32)), jnp.asarray(1e-3, f32),
    )  # fmt: skip
    p0 = (arr(k, scale=0.1), arr(16, 3, scale=0.2), arr(3, scale=0.01))
    flat, unravel = ravel_pytree(p0)

    def pose_fn(x):
        res = registration_pose._residuals(unravel(x), pose_terms, skeleton, jnp.asarray(rows))
        return jnp.concatenate([r.ravel() for r in res])

    jac, cols = _jacobians(pose_fn, flat)
    np.testing.assert_allclose(jac, cols, atol=1e-5 * np.abs(cols).max())
