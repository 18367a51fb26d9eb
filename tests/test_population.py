"""Phenotype weights, the body generator and the population sampler."""

import numpy as np
import pytest

from springjax import mpfb
from springjax import population as P

NEUTRAL = np.array([[0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1 / 3, 1 / 3, 1 / 3, 0.5, 0.5]])


@pytest.fixture(scope="module")
def gen():
    return P.load_generator()


@pytest.mark.parametrize("name", ["gender", "age", "muscle", "weight", "cupsize", "firmness"])
def test_hat_variables_are_partitions_of_unity(name):
    x = np.linspace(0, 1, 41)
    w = P.variable_weights(name, x)
    np.testing.assert_allclose(sum(w.values()), 1.0)
    assert all((val >= 0).all() for val in w.values())
    names, knots = P._CORNERS[name]
    for corner, k in zip(names, knots, strict=True):  # at a knot, only that corner counts
        at = P.variable_weights(name, np.array([k]))
        assert at[corner][0] == pytest.approx(1.0)


def test_hat_values_between_knots():
    w = P.variable_weights("age", np.array([0.34375]))  # half-way between child and young
    assert w["child"][0] == pytest.approx(0.5) and w["young"][0] == pytest.approx(0.5)
    w = P.variable_weights("weight", np.array([0.75]))
    assert w["averageweight"][0] == pytest.approx(0.5) and w["maxweight"][0] == pytest.approx(0.5)
    assert P.variable_weights("gender", np.array([0.2]))["male"][0] == pytest.approx(0.2)


@pytest.mark.parametrize(
    ("name", "x", "expected"),
    [
        ("height", 0.5, {"minheight": 0.0, "maxheight": 0.0}),
        ("height", 0.0, {"minheight": 1.0, "maxheight": 0.0}),
        ("height", 0.75, {"minheight": 0.0, "maxheight": 0.5}),
        ("proportions", 0.25, {"uncommonproportions": 0.5, "idealproportions": 0.0}),
        ("proportions", 1.0, {"uncommonproportions": 0.0, "idealproportions": 1.0}),
    ],
)
def test_one_sided_variables(name, x, expected):
    w = P.variable_weights(name, np.array([x]))
    for k, val in expected.items():
        assert w[k][0] == pytest.approx(val)


def test_age_value():
    np.testing.assert_allclose(P.age_value([1, 11, 25, 90, 57.5]), [0, 0.1875, 0.5, 1.0, 0.75])


def test_family_weights_sum_to_one():
    rng = np.random.default_rng(0)
    ph = rng.uniform(0, 1, size=(5, 11))
    w = P.phenotype_weights(ph)
    universal = sum(val for k, val in w.items() if k.startswith("macrodetails/universal-"))
    np.testing.assert_allclose(universal, 1.0)
    race = sum(
        val for k, val in w.items() if k.count("/") == 1 and k.startswith("macrodetails/") and "universal" not in k
    )
    np.testing.assert_allclose(race, 1.0)  # race x gender x age corners
    breast = sum(val for k, val in w.items() if k.startswith("breast/"))
    np.testing.assert_allclose(breast, 1.0)  # gender x age x muscle x weight x cup x firmness


def test_race_weights_follow_the_blend():
    ph = NEUTRAL.copy()
    ph[0, 6:9] = [1.0, 0.0, 0.0]
    ph[0, 0], ph[0, 1] = 1.0, 0.5
    w = P.phenotype_weights(ph)
    assert w["macrodetails/african-male-young"][0] == pytest.approx(1.0)
    assert w["macrodetails/asian-male-young"][0] == 0.0


def test_body_is_base_plus_weighted_targets(gen, template):
    # One local edit: the body must be base + 0.7 x that target (then grounded).
    e = gen.edits_from_dict({"legs/measure-calf-circ": 0.7})
    w = gen.weights(NEUTRAL, e)
    body = gen.bodies(NEUTRAL, e)[0].astype(np.float64)
    expected = template.vertices.copy().reshape(-1)
    for j in np.flatnonzero(w[0]):
        t = mpfb.load_target(gen.target_names[j])
        keep = t.indices < template.n_vertices
        idx = (3 * t.indices[keep][:, None] + np.arange(3)).reshape(-1)
        expected[idx] += w[0, j] * mpfb.DECIMETRE * t.offsets[keep].reshape(-1)
    expected = expected.reshape(-1, 3)
    expected[:, 1] -= expected[:, 1].min()
    np.testing.assert_allclose(body, expected, atol=2e-6)
    calf = mpfb.load_target("legs/measure-calf-circ-incr")
    assert w[0, gen.target_names.index("legs/measure-calf-circ-incr")] == pytest.approx(0.7)
    assert calf.indices.size > 0


def test_edits_sign_selects_target(gen):
    w = gen.weights(NEUTRAL, gen.edits_from_dict({"torso/measure-waist-circ": -0.4}))
    assert w[0, gen.target_names.index("torso/measure-waist-circ-decr")] == pytest.approx(0.4)
    assert w[0, gen.target_names.index("torso/measure-waist-circ-incr")] == 0.0


def test_sampler_is_deterministic_and_draws_are_independent():
    a = P.sample_population(6, seed=3)
    b = P.sample_population(6, seed=3)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    tail = P.sample_population(2, seed=3, start=4)  # body i depends only on (seed, i)
    np.testing.assert_array_equal(tail.vertices, a.vertices[4:])
    c = P.sample_population(6, seed=4)
    assert not np.array_equal(c.vertices, a.vertices)


def test_population_is_plausible():
    pop = P.sample_population(40, seed=0)
    assert pop.vertices.shape == (40, 13380, 3) and pop.vertices.dtype == np.float32
    np.testing.assert_allclose(pop.vertices[:, :, 1].min(axis=1), 0.0, atol=1e-6)  # on the floor
    stature = pop.vertices[:, :, 1].max(axis=1)
    assert 1.4 < stature.min() and stature.max() < 2.1
    assert set(pop.sex) == {"female", "male"}
    assert stature[pop.sex == "male"].mean() > stature[pop.sex == "female"].mean()
    assert (pop.age_years >= 18).all() and (pop.age_years <= 80).all()
    assert ((pop.phenotypes >= 0) & (pop.phenotypes <= 1)).all()


def test_symmetric_by_default_and_optional_asymmetry():
    names = P.load_generator().edit_names
    li, ri = names.index("legs/upperleg-scale-horiz-l"), names.index("legs/upperleg-scale-horiz-r")
    sym = P.sample_population(3, seed=1)
    np.testing.assert_array_equal(sym.edits[:, li], sym.edits[:, ri])
    asym = P.sample_population(3, seed=1, settings=P.SamplerSettings(asymmetry_sd=0.2))
    assert np.abs(asym.edits[:, li] - asym.edits[:, ri]).max() > 0.01


def test_one_sex():
    pop = P.sample_population(5, seed=0, settings=P.SamplerSettings(sex="female"))
    assert set(pop.sex) == {"female"} and (pop.phenotypes[:, 0] < 0.5).all()


def test_bad_inputs(gen):
    with pytest.raises(ValueError, match="n must be a positive integer"):
        P.sample_population(0)
    bad = NEUTRAL.copy()
    bad[0, 3] = 1.2
    with pytest.raises(ValueError, match=r"phenotype 'weight' of body 0 is 1.2; values must lie in \[0, 1\]"):
        gen.weights(bad)
    with pytest.raises(ValueError, match="must have shape"):
        gen.weights(NEUTRAL[:, :5])
    with pytest.raises(ValueError, match="Did you mean legs/measure-calf-circ"):
        gen.edits_from_dict({"legs/measure-calf-cir": 0.1})
    with pytest.raises(ValueError, match="sex must be"):
        P.SamplerSettings(sex="robot")
    with pytest.raises(ValueError, match=r"lie in \[-1, 1\]"):
        gen.weights(NEUTRAL, gen.edits_from_dict({"legs/measure-calf-circ": 2.0}))
