"""Registration: the energy's pieces against independent computations, then whole scans
(point cloud and mesh) against the simulator's ground truth, bad input, and resumable runs."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from springjax import mesh, registration
from springjax.batch import register_many
from springjax.errors import SolveError
from springjax.population import sample_population
from springjax.registration import RegistrationSettings, register
from springjax.scans import Scan, ScanSettings, simulate_scan, write_scan


@pytest.fixture(scope="module")
def model(small_model):
    return small_model


@pytest.fixture(scope="module")
def body():
    return np.asarray(sample_population(1, seed=4242).vertices[0])  # not a training body


def _errors(result, scan):
    tr = scan.truth
    truth = tr.source_vertices.astype(np.float64) @ tr.rotation.T + tr.translation
    return np.linalg.norm(result.vertices - truth, axis=1), tr.vertex_in_hole


def test_preconditioner_blocks_are_jtj_diagonal_blocks(template):
    """The block-Jacobi preconditioner inverts exactly the 12 × 12 diagonal blocks of JᵀJ,
    probed here with unit vectors through the JAX residual's JVP and transposed JVP."""
    rng = np.random.default_rng(0)
    v = template.vertices
    e = mesh.edges(template.faces)
    f32 = jnp.float64  # exact comparison under x64
    n = mesh.vertex_normals(v, template.faces)
    w = (rng.random(len(v)) > 0.3).astype(np.float64)
    marker_idx = jnp.asarray([5, 100, 2000])
    terms = registration._FreeTerms(
        jnp.asarray(v, f32), jnp.asarray(np.c_[v - v.mean(0), np.ones(len(v))], f32), jnp.asarray(e[:, 0]),
        jnp.asarray(e[:, 1]), jnp.asarray([1.0, 1.0, 1.0, 0.5], f32), jnp.asarray(7.0, f32), jnp.asarray(1e-3, f32),
        jnp.asarray(v + 0.01, f32), jnp.asarray(n, f32), jnp.asarray(w), jnp.asarray(0.2, f32), marker_idx,
        jnp.asarray(v[[5, 100, 2000]], f32), jnp.asarray(0.3, f32),
    )  # fmt: skip
    point = terms.weights * 0.2 + jnp.zeros(len(v), f32).at[marker_idx].add(0.3)
    solver = registration._BlockJacobiNormalCG(
        jnp.asarray(np.bincount(e.ravel()), f32), 7.0 * jnp.tile(terms.g**2, 3), terms.vt, point, terms.weights,
        terms.normals, terms.identity, rtol=1e-4, atol=1e-10, max_steps=10,
    )  # fmt: skip
    d0 = jnp.zeros((len(v), 3, 4), f32)
    fn = lambda d: registration._free_residuals(d, terms)  # noqa: E731
    _, vjp = jax.vjp(fn, d0)
    jtj = jax.jit(lambda x: vjp(jax.jvp(fn, (d0,), (x,))[1])[0])
    inverse = np.asarray(solver.block_inverse())
    for i in (5, 17, 2000):  # a marker vertex, a data-free or data vertex, another marker
        block = np.stack([np.asarray(jtj(d0.at[i].set(jnp.eye(12)[k].reshape(3, 4))))[i].ravel() for k in range(12)])
        np.testing.assert_allclose(inverse[i] @ block, np.eye(12), atol=1e-8)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    rot = registration._rotation(jnp.asarray([0.1, -0.05, 0.02]))
    dst = 1.3 * src @ np.asarray(rot).T + [0.5, -1.0, 2.0]
    s, r, t = registration._umeyama(src, dst, with_scale=True)
    assert s == pytest.approx(1.3) and np.allclose(r, np.asarray(rot), atol=1e-6) and np.allclose(t, [0.5, -1, 2])


def test_rotation_series_matches_expm():
    omega = jnp.asarray([0.03, -0.02, 0.05])
    k = jnp.array([[0, -0.05, -0.02], [0.05, 0, -0.03], [0.02, 0.03, 0]])
    np.testing.assert_allclose(registration._rotation(omega), jax.scipy.linalg.expm(k), atol=1e-9)


def test_point_cloud_hole_boundary_is_found():
    """A flat disc with a hole: points on both rims are flagged, interior ones are not."""
    rng = np.random.default_rng(2)
    p = rng.uniform(-1, 1, size=(20000, 2))
    r = np.linalg.norm(p, axis=1)
    p = p[(r < 1) & (r > 0.3)]
    pts = np.c_[p, np.zeros(len(p))]
    normals = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    _, idx = registration.cKDTree(pts).query(pts, k=16)
    flag = registration._boundary_points(pts, normals, idx, 150.0)
    r = np.linalg.norm(p, axis=1)
    assert flag[r < 0.31].mean() > 0.5 and flag[r > 0.99].mean() > 0.5
    assert flag[(r > 0.4) & (r < 0.9)].mean() < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["points", "mesh"])
def test_registration_reaches_the_truth(template, model, body, kind):
    """Point clouds and meshes (this one non-manifold) of a body no model was trained on."""
    scan = simulate_scan(body, seed=3, settings=ScanSettings(kind=kind, n_points=60_000))
    if kind == "mesh":  # make it non-manifold: a fin of two extra faces on one edge
        f = scan.faces
        fin = np.array([[f[0, 0], f[0, 1], f[1, 2]], [f[0, 1], f[0, 0], f[1, 2]]], dtype=f.dtype)
        scan = dataclasses.replace(scan, faces=np.concatenate([f, fin]))
    res = register(template, scan, model=model)
    err, in_hole = _errors(res, scan)
    assert res.success and not res.message
    # A 50-body, 20-component model of another sampler's bodies fits this one less well than the
    # default 3,000-body model (0.8 mm mean in benchmarks/registration.py): its exact stage-2
    # optimum is 5.5 mm from the truth here (4.4 mm when a miscompiled Jacobian stopped it
    # short), and the free-form rounds bring every figure within a few millimetres (4.0 mm mean,
    # 10.5 mm p95).
    assert err.mean() < 0.005 and np.percentile(err, 95) < 0.012 and err[in_hole].mean() < 0.008, (
        err.mean(), np.percentile(err, 95), err[in_hole].mean(),
    )  # fmt: skip
    assert np.median(res.residuals[res.data_driven]) < 0.001 and res.coarse_vertices.shape == (template.n_vertices, 3)
    # holes and hands follow the smoothness term, not data
    assert not res.data_driven[template.regions["hands"]].any()
    assert res.data_driven[in_hole].mean() < 0.2 and res.data_driven.mean() > 0.5
    assert [s["stage"] for s in res.stats] == ["scan", "coarse", "free", "free", "free", "unpose"]


@pytest.mark.slow
def test_free_form_rounds_improve_on_the_coarse_fit(template, model, body):
    scan = simulate_scan(body, seed=5, settings=ScanSettings(n_points=60_000))
    res = register(template, scan, model=model)
    truth = scan.truth.source_vertices @ scan.truth.rotation.T + scan.truth.translation
    final = np.linalg.norm(res.vertices - truth, axis=1).mean()
    coarse = np.linalg.norm(res.coarse_vertices - truth, axis=1).mean()
    assert final < 0.9 * coarse


@pytest.mark.slow
def test_millimetre_scans_and_missing_normals(template, model, body):
    scan = simulate_scan(body, seed=6, settings=ScanSettings(n_points=60_000))
    mm = Scan(points=scan.points * 1000, normals=np.zeros_like(scan.points), faces=None,
              markers={k: m * 1000 for k, m in scan.markers.items()})  # fmt: skip
    with pytest.raises(ValueError, match="millimetres"):
        register(template, mm, model=model)
    res = register(template, mm, model=model, units="mm")
    assert res.stats[0]["estimated_normals"] and res.success
    err = np.linalg.norm(res.vertices / 1000 - (scan.truth.source_vertices @ scan.truth.rotation.T
                                                + scan.truth.translation), axis=1)  # fmt: skip
    # The result comes back in the scan's units (mm): a units slip would be off by metres. With
    # estimated normals the 50-body test model lands 7.1 mm from the truth here (its exact
    # stage-2 optimum; 4.4 mm when a miscompiled Jacobian stopped that fit short).
    assert err.mean() < 0.010


def test_bad_input_is_rejected_before_solving(template, body):
    scan = simulate_scan(body, seed=7, settings=ScanSettings(n_points=20_000))
    with pytest.raises(ValueError, match="at least 2,000"):
        register(template, scan.points[:100])
    bad = scan.points.copy()
    bad[10] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        register(template, bad)
    with pytest.raises(ValueError, match="did you mean acromion_l"):
        register(template, scan, markers={"acromion_left": scan.markers["acromion_l"]})
    with pytest.raises(ValueError, match="units must be"):
        register(template, scan, units="inch")
    with pytest.raises(ValueError, match="unknown template region"):
        register(template, scan, settings=RegistrationSettings(data_free_regions=("tail",)))
    with pytest.raises(ValueError, match="stiffness"):
        RegistrationSettings(stiffness=(1.0, -1.0))


def test_something_that_is_not_a_body_is_flagged(template):
    """A 1.7 m ellipsoid with no markers: the result says it failed instead of pretending."""
    rng = np.random.default_rng(3)
    u = rng.normal(size=(30000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = u * [0.25, 0.85, 0.2] + [0, 0.85, 0]
    settings = RegistrationSettings(stiffness=(10.0,))
    res = register(template, pts, settings=settings)
    assert not res.success and "body" in res.message
    # A result is a pytree of NumPy arrays, as a fit's is.
    leaves = jax.tree_util.tree_leaves(res)
    assert len(leaves) == 8 and all(isinstance(a, np.ndarray) for a in leaves)
    with pytest.raises(SolveError, match="is this a body scan"):
        register(template, pts, settings=settings, throw=True)


@pytest.mark.slow
def test_register_many_resumes(template, model, body, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(2):
        write_scan(scans / f"s{i}.ply", simulate_scan(body, seed=i, settings=ScanSettings(n_points=30_000)))
    (scans / "broken.ply").write_bytes(b"not a ply")
    # A readable scan with a damaged sidecar (a truncated truth.npz), recorded with the file named.
    write_scan(scans / "bad_sidecar.ply", simulate_scan(body, seed=9, settings=ScanSettings(n_points=5_000)))
    (scans / "bad_sidecar.truth.npz").write_bytes(b"PK\x03\x04 truncated")
    out = tmp_path / "out"
    seen = []
    paths = register_many(
        template, scans, out, model=model, write="both", on_progress=lambda i, n, msg: seen.append(msg)
    )
    assert sorted(p.name for p in paths) == ["s0.obj", "s1.obj"] and len(seen) == 4
    record = json.loads((out / "s0.registration.json").read_text())
    assert (out / "s0.rest.obj").is_file() and record["rest_mesh"].endswith("s0.rest.obj")
    assert np.asarray(record["pose"]).shape == (17, 3)
    with pytest.raises(ValueError, match="write must be"):
        register_many(template, scans, out, model=model, write="posed_and_rest")
    assert json.loads((out / "broken.registration.json").read_text())["success"] is False
    damaged = json.loads((out / "bad_sidecar.registration.json").read_text())
    assert damaged["success"] is False and "truth.npz is not a readable scan truth file" in damaged["message"]
    assert json.loads((out / "s0.registration.json").read_text())["success"] is True
    # an interrupted run: one result lost; the rerun redoes only that one
    (out / "s1.registration.json").unlink()
    seen.clear()
    again = register_many(template, scans, out, model=model, on_progress=lambda i, n, msg: seen.append(msg))
    assert sum("done before" in m for m in seen) == 1 and any(m.startswith("s1.ply: ok") for m in seen)
    assert sum("failed before" in m for m in seen) == 2  # failures are not reported as done ...
    assert sorted(p.name for p in again) == ["s0.obj", "s1.obj"]  # ... nor their (missing) meshes returned
    # Asked to, a rerun tries the failures again (they fail again) and leaves the rest.
    seen.clear()
    register_many(template, scans, out, model=model, retry_failed=True, on_progress=lambda i, n, msg: seen.append(msg))
    assert sum("done before" in m for m in seen) == 2 and not any("failed before" in m for m in seen)


def test_register_many_gives_scans_that_share_a_stem_their_own_outputs(template, model, body, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    write_scan(scans / "p.ply", simulate_scan(body, seed=1, settings=ScanSettings(n_points=30_000)))
    mesh_scan = simulate_scan(body, seed=2, settings=ScanSettings(kind="mesh"))
    trimesh.Trimesh(mesh_scan.points, mesh_scan.faces, process=False).export(scans / "p.obj")
    out = tmp_path / "out"
    paths = register_many(template, scans, out, model=model)
    assert sorted(p.name for p in paths) == ["p.obj.obj", "p.ply.obj"] and all(p.is_file() for p in paths)
    records = {p.name: json.loads(p.read_text()) for p in out.glob("*.registration.json")}
    assert sorted(records) == ["p.obj.registration.json", "p.ply.registration.json"]
    assert {Path(r["scan"]).name for r in records.values()} == {"p.ply", "p.obj"}
    # p.ply owns the stem's sidecars (its markers); p.obj does not read them, so it is
    # registered without markers: oriented from its points.
    assert records["p.ply.registration.json"]["success"], records["p.ply.registration.json"]["message"]
    obj_stages = [s["stage"] for s in records["p.obj.registration.json"]["stats"]]
    assert "orient" in obj_stages and "orient" not in [s["stage"] for s in records["p.ply.registration.json"]["stats"]]


# Run register_many in a process of its own (the one a test kills).
_DRIVER = """
import sys
import springjax as sj
from springjax.registration import RegistrationSettings
model = sj.SpringModel.load(sys.argv[3])
settings = RegistrationSettings(stiffness=(10.0, 3.0), coarse_iterations=2)
sj.register_many(sj.load_template(), sys.argv[1], sys.argv[2], model=model, settings=settings)
"""


@pytest.mark.slow
def test_register_many_killed_and_rerun_loses_nothing(body, small_model_file, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(4):
        scan = simulate_scan(body, seed=i, settings=ScanSettings(n_points=4000, markers=True))
        write_scan(scans / f"s{i}.ply", scan)
    run = [sys.executable, "-c", _DRIVER, str(scans)]
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    # The three runs share a compile cache: the later two load what the first compiled.
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax")}
    proc = subprocess.Popen([*run, str(killed), str(small_model_file)], env=env)
    try:
        deadline = time.monotonic() + 600
        while not list(killed.glob("*.registration.json")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)  # kill -9, mid-run: the second scan is being registered or written
    finally:
        proc.wait()
    done_at_kill = len(list(killed.glob("*.registration.json")))
    assert 1 <= done_at_kill < 4
    subprocess.run([*run, str(killed), str(small_model_file)], check=True, env=env)  # the rerun
    subprocess.run([*run, str(whole), str(small_model_file)], check=True, env=env)  # never interrupted
    visible = lambda folder: sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))  # noqa: E731
    assert (
        visible(killed)
        == visible(whole)
        == sorted([f"s{i}.obj" for i in range(4)] + [f"s{i}.registration.json" for i in range(4)])
    )
    for i in range(4):
        a, b = (json.loads((f / f"s{i}.registration.json").read_text()) for f in (killed, whole))
        assert a["success"] and b["success"] and a["message"] == b["message"]
        np.testing.assert_array_equal(
            trimesh.load(killed / f"s{i}.obj", process=False).vertices,
            trimesh.load(whole / f"s{i}.obj", process=False).vertices,
        )
