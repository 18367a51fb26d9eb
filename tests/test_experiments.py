"""springjax.experiments (Table II, leakage, figure rows) and springjax.viewer (plotly)."""

import matplotlib

matplotlib.use("Agg")
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pytest

from springjax import experiments
from springjax.measure_table import MEASUREMENTS
from springjax.viewer import body_figure


@pytest.fixture(scope="module")
def model(small_model):
    return small_model


def test_table2_edits_the_calf_by_five_centimetres(model):
    t = experiments.table2(model)
    assert set(t) == {"global", "local"} and len(t["local"]) == 23
    # the calibrated mappings re-measure an edit as itself to first order; a 5 cm edit adds the
    # calf's second-order response (5.12 cm on the default model, 5.20 on this 50-body one)
    assert t["local"]["calf_circumference"] == pytest.approx(0.05, abs=0.003)
    assert abs(t["local"]["head_height"]) < 1e-4  # far from the calf: no leakage in the local mapping
    assert len(experiments.PAPER_TABLE2["local"]) == len(experiments.TABLE2_COLUMNS) == len(experiments.TABLE2_SHORT)


def test_edit_offsets_follow_the_derivative_of_measure_after_generate(model):
    # Independent of edit_offsets' own steps: a central difference of the offsets against the
    # forward-mode derivative of measure(generate(f)) along the edited parameter.
    i = model.parameter_names.index("thigh_length")
    f = model.mean_parameters
    e = jnp.zeros_like(f).at[i].set(1.0)
    _, tangent = jax.jvp(lambda g: model.measure(model.generate(g, mapping="local")), (f,), (e,))
    h = 2e-3
    plus = experiments.edit_offsets(model, "thigh_length", h, "local")
    minus = experiments.edit_offsets(model, "thigh_length", -h, "local")
    # A swept girth (thigh, calf: the largest of several planes) has a kink where the largest
    # plane changes; a central difference across it averages the two one-sided slopes.
    smooth = np.array([MEASUREMENTS[n].sweep is None for n in model.parameter_names])
    assert smooth.sum() >= 20
    np.testing.assert_allclose(((plus - minus) / (2 * h))[smooth], np.asarray(tangent)[smooth], atol=2e-3)
    assert float(tangent[i]) == pytest.approx(1.0, abs=0.05)  # calibrated: the edit re-measures as itself
    np.testing.assert_array_equal(experiments.edit_offsets(model, "thigh_length", 0.0, "local"), 0.0)


def test_leakage_matrix_is_near_identity_for_the_local_mapping(model):
    m = experiments.leakage_matrix(model, "local")
    assert m.shape == (23, 23)
    # calibration makes the Jacobian the identity at the mean; a 1-sd edit adds second-order
    # terms (up to ~6% on the 50-body test model)
    np.testing.assert_allclose(np.diag(m), 1.0, atol=0.1)
    far = [
        m[i, j]
        for i, a in enumerate(model.parameter_names)
        for j, b in enumerate(model.parameter_names)
        if not experiments.adjacent_parameters(model, a, b)
    ]
    assert np.abs(far).max() < 0.02


def test_adjacent_parameters(model):
    assert experiments.adjacent_parameters(model, "calf_circumference", "calf_length")
    assert experiments.adjacent_parameters(model, "calf_circumference", "thigh_circumference")  # parts touch
    assert not experiments.adjacent_parameters(model, "calf_circumference", "head_height")


def test_render_edits_draws_one_body_per_edit(model):
    fig, ax = plt.subplots()
    experiments.render_edits(ax, model, ["chest_breadth", "waist_thickness"], "local")
    assert len(ax.collections) == 3 and ax.texts[0].get_text() == "mean body"
    plt.close(fig)


def test_body_figure(model):
    pytest.importorskip("plotly")

    v = np.asarray(model.generate(model.mean_parameters))
    fig = body_figure({"a": v, "b": v + 0.01}, model.template.faces, title="two")
    assert [t.type for t in fig.data] == ["mesh3d", "mesh3d"] and len(fig.data[0].i) == model.template.n_faces
    assert fig.data[1].x.min() > fig.data[0].x.max()  # side by side, not overlapping
    assert len(body_figure(v, model.template.faces).data) == 1
    with pytest.raises(ValueError, match="faces"):
        body_figure(v, model.template.faces[:, :2])
    with pytest.raises(ValueError, match="no bodies"):
        body_figure({}, model.template.faces)
