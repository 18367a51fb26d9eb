"""Phenotype weights, the body generator and the population sampler."""

import numpy as np
import pytest

import springjax as sj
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


def test_training_population_is_the_calibrated_stream_and_a_heavier_share():
    # The default model's bodies: the first n - m of the calibrated stream, then m bodies of the
    # heavier settings from HEAVIER_START on (so no calibrated body is trained on twice or held
    # out by mistake), each row the sampler's own body.
    pop = P.sample_training_population(10, seed=3)
    m = round(P.HEAVIER_SHARE * 10)
    calibrated = P.sample_population(10 - m, seed=3)
    heavier = P.sample_population(m, seed=3, start=P.HEAVIER_START, settings=P.HEAVIER)
    np.testing.assert_array_equal(pop.vertices, np.concatenate([calibrated.vertices, heavier.vertices]))
    np.testing.assert_array_equal(pop.phenotypes[10 - m :], heavier.phenotypes)
    assert pop.indices.tolist() == [*range(10 - m), *range(P.HEAVIER_START, P.HEAVIER_START + m)]
    assert len(pop.sex) == len(pop.age_years) == len(pop.resampled) == len(pop.edits) == 10
    # The heavier rows' weight variable is drawn round HEAVIER_WEIGHT's mean, above the
    # calibrated sexes' (0.95, 0.99), so their mean lies above the calibrated rows'.
    w = P.PHENOTYPE_NAMES.index("weight")
    assert P.HEAVIER_WEIGHT[0] > max(b.weight[0] for b in P.CALIBRATED.values())
    assert pop.phenotypes[10 - m :, w].mean() > pop.phenotypes[: 10 - m, w].mean()
    assert P.sample_training_population(2, seed=3).indices.tolist() == [0, 1]  # round(0.4) = 0 heavier
    with pytest.raises(ValueError, match="positive integer"):
        P.sample_training_population(0)


def test_population_is_plausible():
    pop = P.sample_population(40, seed=0)
    assert pop.vertices.shape == (40, 13380, 3) and pop.vertices.dtype == np.float32
    np.testing.assert_allclose(pop.vertices[:, :, 1].min(axis=1), 0.0, atol=1e-6)  # on the floor
    stature = pop.vertices[:, :, 1].max(axis=1)
    assert 1.4 < stature.min() and stature.max() < 2.1
    assert set(pop.sex) == {"female", "male"}
    assert stature[pop.sex == "male"].mean() > stature[pop.sex == "female"].mean()
    assert (pop.age_years >= 18).all() and (pop.age_years <= 80).all()
    upper = np.ones(len(P.PHENOTYPE_NAMES))
    upper[P.PHENOTYPE_NAMES.index("weight")] = P.WEIGHT_MAX
    assert ((pop.phenotypes >= 0) & (pop.phenotypes <= upper)).all()
    assert pop.resampled.shape == (40,) and (pop.resampled >= 0).all()
    assert not any(P.body_problems(pop.vertices))  # every body kept passes the check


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
    bad[0, 3] = P.WEIGHT_MAX + 0.1
    with pytest.raises(ValueError, match=r"phenotype 'weight' of body 0 is 2.1; values must lie in \[0, 2\]"):
        gen.weights(bad)
    bad = NEUTRAL.copy()
    bad[0, 2] = 1.2
    with pytest.raises(ValueError, match=r"phenotype 'muscle' of body 0 is 1.2; values must lie in \[0, 1\]"):
        gen.weights(bad)
    with pytest.raises(ValueError, match="must have shape"):
        gen.weights(NEUTRAL[:, :5])
    with pytest.raises(ValueError, match="Did you mean legs/measure-calf-circ"):
        gen.edits_from_dict({"legs/measure-calf-cir": 0.1})
    with pytest.raises(ValueError, match="sex must be"):
        P.SamplerSettings(sex="robot")
    with pytest.raises(ValueError, match=r"lie in \[-1, 1\]"):
        gen.weights(NEUTRAL, gen.edits_from_dict({"legs/measure-calf-circ": 2.0}))


def test_weight_past_the_max_corner_continues_the_average_to_max_segment(gen):
    # The weight variable is piecewise linear in x; past x = 1 it extends the segment from
    # 0.5 to 1, so the body at 1.5 is the straight-line extrapolation of the bodies at 0.5 and 1.
    def at(x):
        ph = NEUTRAL.copy()
        ph[0, 3] = x
        return gen.bodies(ph)[0].astype(np.float64)

    w = P.variable_weights("weight", np.array([1.5]))
    assert w["averageweight"][0] == pytest.approx(-1.0) and w["maxweight"][0] == pytest.approx(2.0)
    half, one, far = at(0.5), at(1.0), at(1.5)
    np.testing.assert_allclose(far, one + (one - half), atol=2e-5)
    assert P.variable_weights("weight", np.array([0.75]))["maxweight"][0] == pytest.approx(0.5)  # unchanged below 1


def test_body_problems_flags_broken_bodies_only(template):
    v = np.asarray(template.vertices, dtype=np.float64)
    assert P.body_problems(v) == [""]
    inside_out = v.copy()
    inside_out[:, 0] *= -1  # a mirror image turns the surface inside out
    assert "volume" in P.body_problems(inside_out)[0]
    torn = v.copy()
    torn[100] += [0.5, 0.0, 0.0]  # one vertex pulled half a metre out
    assert "edge lengths" in P.body_problems(torn)[0]
    many = P.body_problems(np.stack([v, torn]))
    assert many[0] == "" and many[1]


def test_sampler_resamples_a_failed_body_from_its_own_next_stream(monkeypatch):
    # Make the check fail every body's first draw: each is drawn again from (seed, i, 1).
    real = P.body_problems
    calls = {"n": 0}

    def first_draw_fails(vertices, template=None):
        calls["n"] += 1
        return ["forced"] * len(vertices) if calls["n"] == 1 else real(vertices, template)

    monkeypatch.setattr(P, "body_problems", first_draw_fails)
    pop = P.sample_population(3, seed=5)
    np.testing.assert_array_equal(pop.resampled, [1, 1, 1])
    first = P.sample_parameters(np.arange(3), 5, P.SamplerSettings(), P.load_generator().modifiers)[0]
    assert not np.allclose(pop.phenotypes, first.astype(np.float32))  # not the first draw
    redraw = P.sample_parameters(np.arange(3), 5, P.SamplerSettings(), P.load_generator().modifiers, np.ones(3))[0]
    np.testing.assert_allclose(pop.phenotypes, redraw.astype(np.float32))


def test_sampler_gives_up_with_a_clear_error(monkeypatch):
    monkeypatch.setattr(P, "body_problems", lambda vertices, template=None: ["broken"] * len(vertices))
    with pytest.raises(RuntimeError, match="failed the validity check 2 times"):
        P.sample_population(2, seed=0, settings=P.SamplerSettings(max_attempts=2))


def test_default_population_is_calibrated_to_the_survey():
    # 80 bodies (about 40 per sex): each calibrated mean lies within 0.6 survey sd of the
    # survey's. A 40-body mean has a sampling error of 0.16 sd, and the build factor moves the
    # girths together; the old sampler missed them by 0.9-1.7 sd. benchmarks/population.py
    # checks 3,000 bodies against the 0.25 sd target.
    pop = P.sample_population(80, seed=2)
    names = tuple(P.ANSUR_II["female"])
    m = sj.measure(pop.vertices, names)
    for sex, survey in P.ANSUR_II.items():
        k = pop.sex == sex
        assert k.sum() >= 30
        for name, (mu, sd) in survey.items():
            if sd is not None:
                gap = (np.asarray(m[name])[k].mean() - mu) / sd
                assert abs(gap) < 0.6, f"{sex} {name}: {gap:+.2f} survey sds from the survey's mean"


def test_bodies_from_weights_is_the_generators_product_and_checks_its_shape(gen):
    ph = np.repeat(NEUTRAL, 2, axis=0)
    ph[1, 3] = 0.9
    np.testing.assert_array_equal(gen.bodies_from_weights(gen.weights(ph)), gen.bodies(ph))
    with pytest.raises(ValueError, match=r"weights must have shape \(n, \d+\), got \(2, 5\)"):
        gen.bodies_from_weights(np.zeros((2, 5)))
