"""The scan simulator: topology, holes, noise, motion, markers, truth, files, errors."""

import numpy as np
import pytest

from springjax import mesh
from springjax import scans as S
from springjax.population import sample_population


@pytest.fixture(scope="module")
def body():
    return sample_population(1, seed=7).vertices[0]


@pytest.fixture(scope="module")
def scan(body):
    return S.simulate_scan(body, seed=1, settings=S.ScanSettings(n_points=60_000))


def _unmove(scan, pts):
    return (np.asarray(pts, dtype=np.float64) - scan.truth.translation) @ scan.truth.rotation


def test_point_scan_counts_and_truth(template, body, scan):
    tr = scan.truth
    assert scan.kind == "points" and 50_000 < len(scan.points) < 60_000  # holes removed some
    np.testing.assert_allclose(tr.rotation @ tr.rotation.T, np.eye(3), atol=1e-12)
    assert np.degrees(np.arccos((np.trace(tr.rotation) - 1) / 2)) <= 5.0 + 1e-9
    assert np.abs(tr.translation).max() <= 0.05
    clean = np.einsum(
        "pk,pkj->pj", tr.barycentric.astype(np.float64), body.astype(np.float64)[template.faces[tr.face_index]]
    )
    resid = np.linalg.norm(_unmove(scan, scan.points) - clean, axis=1)
    assert resid.mean() == pytest.approx(1.596e-3, rel=0.05)  # E|N(0, 1 mm I3)| = 1.596 mm
    np.testing.assert_allclose(np.linalg.norm(scan.normals, axis=1), 1.0, atol=1e-5)


def test_holes_are_empty(template, body, scan):
    pts = _unmove(scan, scan.points)
    for lm, radius in S.DEFAULT_HOLES.values():
        d = np.linalg.norm(pts - body[template.landmarks[lm]], axis=1)
        assert d.min() > radius - 0.005  # only noise can bring a sample inside
    assert scan.truth.near_hole.sum() > 100
    assert scan.truth.vertex_in_hole.sum() > 100
    assert not scan.truth.vertex_in_hole[template.landmarks["nipple_l"]]


def test_markers_are_near_the_landmarks(template, body, scan):
    assert set(scan.markers) == set(template.landmarks)
    for name, m in scan.markers.items():
        assert np.linalg.norm(_unmove(scan, m) - body[template.landmarks[name]]) < 0.012


def test_mesh_scan_has_new_topology_and_real_holes(body):
    s = S.simulate_scan(body, seed=2, settings=S.ScanSettings(kind="mesh"))
    assert s.faces is not None and len(s.points) != len(body)
    assert len(mesh.boundary_loops(s.faces)) >= 5  # two armpits, crotch, head top, soles
    assert s.faces.max() < len(s.points)


def test_outliers(body):
    s = S.simulate_scan(body, seed=3, settings=S.ScanSettings(n_points=20_000, outlier_fraction=0.02))
    assert s.truth.is_outlier.sum() == pytest.approx(0.02 * (~s.truth.is_outlier).sum(), abs=2)
    assert (s.truth.face_index[s.truth.is_outlier] == -1).all()


def test_deterministic(body):
    a = S.simulate_scan(body, seed=4, settings=S.ScanSettings(n_points=5000))
    b = S.simulate_scan(body, seed=4, settings=S.ScanSettings(n_points=5000))
    np.testing.assert_array_equal(a.points, b.points)


def test_files_round_trip(tmp_path, body):
    for kind in ("points", "mesh"):
        s = S.simulate_scan(body, seed=5, settings=S.ScanSettings(n_points=5000, kind=kind))
        path = S.write_scan(tmp_path / f"{kind}.ply", s)
        r = S.read_scan(path)
        np.testing.assert_array_equal(r.points, s.points)
        np.testing.assert_array_equal(r.normals, s.normals)
        assert (r.faces is None) == (kind == "points")
        assert set(r.markers) == set(s.markers) and r.truth is not None
        np.testing.assert_array_equal(r.truth.face_index, s.truth.face_index)
    with pytest.raises(ValueError, match=r"written as \.ply"):
        S.write_scan(tmp_path / "x.obj", s)
    with pytest.raises(ValueError, match="no scan file"):
        S.read_scan(tmp_path / "none.ply")


def test_bad_inputs(body):
    with pytest.raises(ValueError, match=r"cover .* of the body surface"):
        S.simulate_scan(body, settings=S.ScanSettings(holes={"huge": ("crotch", 0.6)}, n_points=5000))
    with pytest.raises(ValueError, match="unknown landmark 'navel'"):
        S.simulate_scan(body, settings=S.ScanSettings(holes={"x": ("navel", 0.05)}, n_points=5000))
    with pytest.raises(ValueError, match="kind must be"):
        S.simulate_scan(body, settings=S.ScanSettings(kind="voxels"))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 13380, 3\)"):
        S.simulate_scan(body[:10])
    bad = body.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        S.simulate_scan(bad)
