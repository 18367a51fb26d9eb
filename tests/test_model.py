"""SpringModel: training on a small population, generate/reshape, locality, transforms, files."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from springjax import mapping
from springjax import model as model_module
from springjax.model import ModelError, SpringModel
from springjax.population import sample_population, sample_training_population


@pytest.fixture(scope="module")
def pop(small_population):
    return small_population


@pytest.fixture(scope="module")
def model(small_model):
    return small_model


def test_shapes_and_info(model):
    assert model.parameter_names[0] == "forearm_length" and len(model.parameter_names) == 23
    assert model.local_basis.shape == (23, 3 * 13380) and model.pca_basis.shape == (20, 3 * 13380)
    assert model.info["n_bodies"] == 50 and 0 < model.info["mask_density"] < 1


def test_generate_reproduces_training_bodies(model, pop):
    f = model.measure(pop.vertices[:5])
    for mp in ("local", "global"):
        v = model.generate(f, mapping=mp)
        assert v.shape == (5, 13380, 3)
        np.testing.assert_allclose(np.asarray(v[..., 1].min(axis=-1)), 0.0, atol=1e-5)  # on the floor
        err = jnp.linalg.norm(
            v - v.mean(1, keepdims=True) - (pop.vertices[:5] - pop.vertices[:5].mean(1, keepdims=True)), axis=-1
        )
        assert float(err.mean()) < 0.03, mp  # a 23-parameter linear model, 50 bodies: cm-level


def test_local_edit_stays_local(model):
    f = model.mean_parameters
    v0 = model.generate(f)
    v1 = model.reshape(f, {"calf_circumference": 0.05})
    d = model.measure(v1) - model.measure(v0)
    names = model.parameter_names
    # Calibrated (the default): the edit re-measures as itself at the mean body.
    assert float(d[names.index("calf_circumference")]) == pytest.approx(0.05, abs=1e-3)
    far = ["head_circumference", "chest_breadth", "forearm_length", "neck_circumference", "shoulder_breadth"]
    for n in far:
        assert abs(float(d[names.index(n)])) < 1e-4, n
    # The head keeps its shape exactly; it only shifts rigidly, because the decoder fixes the
    # vertex centroid and the body is then put back on the floor.
    head = model.template.part_vertices("head")
    shift = np.asarray(v1 - v0)[head]
    assert np.abs(shift - shift.mean(axis=0)).max() < 1e-5


def test_mask_binds_parameters_to_their_parts(template):
    phi = mapping.geodesic_mask(template, 0.25)
    calf = mapping.PARAMETER_PARTS["calf_circumference"]
    idx = list(mapping.PARAMETER_PARTS).index("calf_circumference")
    for p in calf:
        assert phi[template.part_faces(p), idx].mean() > 0.9
    assert phi[template.part_faces("head"), idx].max() == 0
    assert (phi[:, -1] == 1).all()
    with pytest.raises(ValueError, match="epsilon must be > 0"):
        mapping.geodesic_mask(template, 0.0)


def test_jit_vmap_grad(model):
    f = jnp.stack([model.mean_parameters, model.mean_parameters * 1.01])
    a = jax.jit(lambda m, x: m.generate(x))(model, f)
    np.testing.assert_allclose(a, model.generate(f), atol=1e-5)
    b = jax.vmap(model.generate)(f)
    np.testing.assert_allclose(b, a, atol=1e-5)
    g = jax.grad(lambda x: jnp.sum(model.generate(x)[:, 1]))(model.mean_parameters)
    assert g.shape == (23,) and bool(jnp.isfinite(g).all())


def test_save_load_round_trip(tmp_path, model):
    path = model.save(tmp_path / "m.npz")
    back = SpringModel.load(path)
    np.testing.assert_array_equal(back.local_basis, model.local_basis)
    assert back.parameter_names == model.parameter_names and back.info["n_bodies"] == 50
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ModelError, match="not a readable springjax model"):
        SpringModel.load(bad)
    with pytest.raises(ModelError, match="no model file"):
        SpringModel.load(tmp_path / "none.npz")


def test_pca_reconstructs_its_own_data():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(50, 5)) @ rng.normal(size=(5, 300))).astype(np.float32)
    ref = x.copy()
    mean, comps, coeffs, _ = mapping.randomized_pca(x, 5)
    np.testing.assert_allclose(coeffs @ comps.T + mean, ref, atol=1e-3)
    np.testing.assert_allclose(comps.T @ comps, np.eye(5), atol=1e-5)


def test_bad_inputs(model):
    with pytest.raises(ValueError, match="must end in 23 values"):
        model.generate(jnp.zeros(5))
    with pytest.raises(ValueError, match="mapping must be one of 'local', 'global'"):
        model.generate(model.mean_parameters, mapping="pca")
    with pytest.raises(ValueError, match="Did you mean calf_circumference"):
        model.reshape(None, {"calf_circumferense": 0.05})
    with pytest.raises(ValueError, match="not one of this model's semantic parameters"):
        model.reshape(None, {"stature": 0.05})
    with pytest.raises(ValueError, match="at least 10 bodies"):
        SpringModel.train(sample_population(3, seed=0).vertices)


def test_uncalibrated_is_the_plain_least_squares_model(pop, model):
    raw = SpringModel.train(pop, n_components=20, calibrate=False)
    assert not raw.info.get("calibrated") and model.info["calibrated"]
    np.testing.assert_allclose(raw.pca_basis, model.pca_basis, atol=1e-6)  # calibration leaves PCA alone
    v_raw, v_cal = raw.generate(raw.mean_parameters), model.generate(model.mean_parameters)
    np.testing.assert_allclose(v_raw, v_cal, atol=1e-4)  # same body at the mean, where J is taken


def test_the_default_model_trains_in_float32_whatever_the_callers_precision(tmp_path):
    # The default model is built once, by whichever process first needs it, and cached. Built
    # in a float64 process (the suite's, or benchmarks/measurements.py) it was another model,
    # whose local mapping differed from a float32 process's by up to 0.02. Now both build the
    # same file, to the bit.
    assert jax.config.jax_enable_x64  # the suite runs in float64
    built = model_module._build_default(20, 0)
    with jax.enable_x64(False):
        plain = SpringModel.train(sample_training_population(20, seed=0))
    a = np.load(built.save(tmp_path / "built.npz"))
    b = np.load(plain.save(tmp_path / "plain.npz"))
    assert sorted(a.files) == sorted(b.files)
    for name in a.files:
        if name != "meta":  # its training times differ
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
