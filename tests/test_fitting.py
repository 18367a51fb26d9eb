"""fit_measurements: reaches reachable targets, reports unreachable ones, rejects bad input early."""

import jax.numpy as jnp
import numpy as np
import pytest

from springjax.fitting import fit_measurements
from springjax.measurements import measure
from springjax.model import SpringModel
from springjax.population import sample_population


@pytest.fixture(scope="module")
def model():
    return SpringModel.train(sample_population(30, seed=0), n_components=10)


def test_fit_reaches_targets_of_a_real_body(model):
    body = sample_population(1, seed=77).vertices[0]
    truth = measure(body, ["stature", "chest_circumference"])
    targets = {"stature": float(truth["stature"]), "chest": float(truth["chest_circumference"])}
    fit = fit_measurements(model, targets, uncertainty_for=("inseam",))
    assert bool(fit.converged)
    for name, r in fit.residuals.items():
        assert abs(float(r)) < 1e-3, name  # within the 1 mm tolerance
        assert not bool(fit.missed[name])
    assert fit.vertices.shape == (13380, 3)
    # The reported achieved values are the fitted body's own measurements.
    again = measure(fit.vertices, ["stature"])["stature"]
    assert float(again) == pytest.approx(float(fit.achieved["stature"]), abs=1e-6)
    # An unstated measurement comes with a finite, positive uncertainty.
    assert 0 < float(fit.uncertainty["inseam"]) < 0.1
    assert "stature" in fit.table(targets)


def test_unreachable_and_implausible_targets_are_reported_not_crashed(model):
    # A 2.5 m body is reached only by extrapolating far past the training bodies: flagged.
    tall = fit_measurements(model, {"stature": 2.5}, uncertainty_for=())
    assert bool(tall.implausible) and float(tall.prior_distance) > 5
    # With a dominant prior the target cannot be met: it is reported as missed, and by how much.
    held = fit_measurements(model, {"stature": 2.0}, prior_weight=1e8, uncertainty_for=())
    assert bool(held.missed["stature"]) and float(held.residuals["stature"]) < -0.1


def test_bad_targets_fail_before_solving(model):
    with pytest.raises(ValueError, match="Did you mean stature"):
        fit_measurements(model, {"statue": 1.7})
    with pytest.raises(ValueError, match="looks like centimetres or millimetres"):
        fit_measurements(model, {"stature": 1750})
    with pytest.raises(ValueError, match="must be positive"):
        fit_measurements(model, {"stature": -1.7})
    with pytest.raises(ValueError, match="no targets given"):
        fit_measurements(model, {})
    with pytest.raises(ValueError, match="same measurement"):
        fit_measurements(model, {"waist": 0.8, "natural_waist_circumference": 0.8})
    with pytest.raises(ValueError, match="not a target"):
        fit_measurements(model, {"stature": 1.7}, tolerances={"weight": 0.1})
    with pytest.raises(ValueError, match="grams or pounds"):
        fit_measurements(model, {"weight": 70000.0})


def test_batched_fit(model):
    fit = fit_measurements(model, {"stature": jnp.array([1.6, 1.8])}, uncertainty_for=())
    assert fit.vertices.shape == (2, 13380, 3)
    np.testing.assert_allclose(np.asarray(fit.achieved["stature"]), [1.6, 1.8], atol=1e-3)
