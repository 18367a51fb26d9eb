"""fit_measurements: reaches reachable targets, reports unreachable ones, rejects bad input early."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from springjax import compile_cache
from springjax.errors import SolveError
from springjax.fit_problem import Evaluators, fit_data, padded_faces, solve_fn, unexplained_std, volume_form
from springjax.fit_rows import SUPPORT, _pulled_back
from springjax.fitting import FitLevenbergMarquardt, Fitter, _batched, fit_measurements
from springjax.mapping import design_matrix, fit_global
from springjax.measurements import TAPE_MEASURES, measure, restricted_evaluator
from springjax.population import sample_population


@pytest.fixture(scope="module")
def model(small_model):
    return small_model


def test_fit_reaches_targets_of_a_real_body(model):
    body = sample_population(1, seed=77).vertices[0]
    truth = measure(body, ["stature", "chest_circumference"])
    targets = {"stature": float(truth["stature"]), "chest": float(truth["chest_circumference"])}
    fit = fit_measurements(model, targets, uncertainty_for=("inseam",))
    assert bool(fit.success)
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
    assert not fit.may_be_tape_error(None)  # every target met, the body plausible: no hint


def test_a_tape_error_is_suggested_for_several_exact_targets_only(model):
    # A miss or an implausible body, of two or more targets taken as exact: the hint of the CLI
    # and the app. One target alone, or targets given a tolerance, get none.
    odd = {"stature": 1.50, "waist": 1.40}
    exact = fit_measurements(model, odd, uncertainty_for=())
    assert bool(exact.implausible) or any(bool(m) for m in exact.missed.values())
    assert exact.may_be_tape_error(None) and not exact.may_be_tape_error(0.005)
    tall = fit_measurements(model, {"stature": 2.6}, uncertainty_for=())
    assert bool(tall.implausible) and not tall.may_be_tape_error(None)


def test_unreachable_and_implausible_targets_are_reported_not_crashed(model):
    # A 2.6 m body is reached only by extrapolating far past the training bodies: flagged.
    tall = fit_measurements(model, {"stature": 2.6}, uncertainty_for=())
    assert bool(tall.implausible) and float(tall.prior_distance) > 5
    # With a dominant prior the target cannot be met: it is reported as missed, and by how much.
    held = fit_measurements(model, {"stature": 2.0}, prior_weight=1e8, uncertainty_for=())
    assert bool(held.missed["stature"]) and float(held.residuals["stature"]) < -0.1


def test_implausible_holds_at_the_population_extremes(model, small_population):
    """The training population's own extremes (tallest, shortest, heaviest, lightest) fit as
    plausible; a stature beyond its range by more than the margin is implausible."""
    names = ["stature", "chest_circumference", "natural_waist_circumference", "hip_circumference", "weight"]
    every = measure(small_population.vertices, names)
    picks = sorted({int(np.argmax(every["stature"])), int(np.argmin(every["stature"])),
                    int(np.argmax(every["weight"])), int(np.argmin(every["weight"]))})  # fmt: skip
    targets = {n: jnp.asarray(np.asarray(every[n])[picks]) for n in names}
    extremes = fit_measurements(model, targets, uncertainty_for=())
    assert not np.asarray(extremes.implausible).any(), np.asarray(extremes.prior_distance)
    lo, hi = np.asarray(model.range_measurements)[:, model.info["range_names"].index("stature")]
    beyond = fit_measurements(model, {"stature": float(hi + 0.5 * (hi - lo))}, uncertainty_for=())
    assert bool(beyond.implausible)


def test_one_tolerance_for_every_tape_weighs_noisy_targets_as_their_error(model, small_population):
    """``tolerances=τ`` is the mapping with τ for every target in metres (weight keeps 0.1 kg).
    Tapes taken by hand are off by millimetres: weighed at 1 mm the solve bends the body to meet
    those errors, and at their own error it stays nearer the population (a smaller prior
    distance) while every target stays within a few errors."""
    names = ["stature", "chest_circumference", "natural_waist_circumference", "hip_circumference", "weight"]
    bodies = small_population.vertices[[3, 11, 19, 27]]
    truth = measure(bodies, names)
    rng = np.random.default_rng(5)
    noisy = {n: np.asarray(truth[n]) + rng.normal(size=4) * (1.0 if n == "weight" else 0.01) for n in names}
    one = fit_measurements(model, noisy, tolerances=0.01, uncertainty_for=())
    mapped = fit_measurements(model, noisy, tolerances={n: 0.01 for n in names[:-1]}, uncertainty_for=())
    np.testing.assert_array_equal(one.vertices, mapped.vertices)
    exact = fit_measurements(model, noisy, uncertainty_for=())
    assert (one.prior_distance < exact.prior_distance).all(), (one.prior_distance, exact.prior_distance)
    for n in names[:-1]:
        assert (np.abs(one.residuals[n]) < 0.03).all(), n
    for bad, match in ((5, "is in metres"), (0.0, "tolerances must be"), (float("nan"), "tolerances must be")):
        with pytest.raises(ValueError, match=match):
            fit_measurements(model, noisy, tolerances=bad)


def test_bad_targets_fail_before_solving(model):
    with pytest.raises(ValueError, match="Did you mean stature"):
        fit_measurements(model, {"statue": 1.7})
    with pytest.raises(ValueError, match="looks like centimetres or millimetres"):
        fit_measurements(model, {"stature": 1750})
    with pytest.raises(ValueError, match="must be positive"):
        fit_measurements(model, {"stature": -1.7})
    with pytest.raises(ValueError, match="no targets given"):
        fit_measurements(model, {})
    with pytest.raises(ValueError, match="names of one measurement"):
        fit_measurements(model, {"waist": 0.8, "natural_waist_circumference": 0.8})
    with pytest.raises(ValueError, match="not a target"):
        fit_measurements(model, {"stature": 1.7}, tolerances={"weight": 0.1})
    with pytest.raises(ValueError, match="grams or pounds"):
        fit_measurements(model, {"weight": 70000.0})
    # Settings that would give a wrong result quietly are refused by name.
    for bad, match in (
        ({"prior_weight": float("nan")}, "prior_weight must be a finite number"),
        ({"prior_weight": float("inf")}, "prior_weight must be a finite number"),
        ({"residual_scale": 0.0}, "residual_scale must be a finite number"),
        ({"n_residual": -1}, "n_residual must be an integer >= 0"),
        ({"max_steps": 0}, "max_steps must be an integer >= 1"),
    ):
        with pytest.raises(ValueError, match=match):
            fit_measurements(model, {"stature": 1.7}, **bad)
    # One unstated name is one name, not its letters.
    assert Fitter(model, ["stature"], uncertainty_for="waist").unstated == ("natural_waist_circumference",)


def test_batched_fit(model):
    fit = fit_measurements(model, {"stature": jnp.array([1.6, 1.8])}, uncertainty_for=())
    assert fit.vertices.shape == (2, 13380, 3)
    np.testing.assert_allclose(np.asarray(fit.achieved["stature"]), [1.6, 1.8], atol=1e-3)


def test_restricted_evaluation_equals_measure(model):
    # The fit evaluates each measurement on the few vertices it reads (and weight as a cubic
    # form); both must give what measure() gives on the whole body.
    body = np.asarray(sample_population(1, seed=78).vertices[0], np.float64)
    soles = model.template.floor_vertices
    # One of each kind: a height from the floor, a horizontal and an axis-normal section, a
    # maximum over planes, a landmark chain, a height between planes, and weight (all vertices).
    names = ("stature", "chest_circumference", "upper_arm_girth", "max_hip_circumference", "arm_length")
    names += ("waist_height", "across_back", "total_crotch_length", "weight")
    full = measure(body, names)
    for name in names:
        index, one = restricted_evaluator([name], model.template, soles)
        if name != "weight":
            assert len(index) < model.template.n_vertices / 2, name
        got = float(one(jnp.asarray(body[index]), jnp.asarray(1000.0))[0])
        assert got == pytest.approx(float(full[name]), abs=1e-9), name
    rows = np.asarray(model.local_basis, np.float64)
    offset = np.asarray(model.local_offset, np.float64)
    form = np.asarray(volume_form(jnp.asarray(rows), jnp.asarray(offset), padded_faces(model.template.faces)))
    for f in (np.asarray(model.mean_parameters), np.asarray(model.mean_parameters) * 1.1):
        xt = np.append(f, 1.0)
        v = (offset + f @ rows).reshape(-1, 3)
        weight = float(measure(v, "weight")["weight"])
        assert 1000.0 * np.einsum("pqr,p,q,r->", form, xt, xt, xt) == pytest.approx(weight, rel=1e-10)


def test_looped_sections_and_tapes_equal_each_measurements_own_gradient(model):
    # A fit evaluates its girths and tapes as a few looped classes (fit_rows.Loops), their
    # planes placed outside the loops and differentiated by forward mode; each value and
    # gradient must be what its own evaluator and one reverse pass give, masked or not, with
    # fast and with wide slots.
    names = ("chest_circumference", "hip_circumference", "hip_breadth", "stature")
    names += ("arm_length", "total_crotch_length", "outside_leg_length", "cervicale_to_wrist_length")  # taut: a fan
    fitter = Fitter(model, ["stature"], n_residual=6)
    evs = {mode: Evaluators(model, names, mode) for mode in ("fast", "wide")}
    body = fit_data(model, evs["fast"], fitter.settings)
    x = jnp.asarray(np.random.default_rng(3).normal(size=body.rows.shape[0]) * 0.5)
    v = (np.asarray(body.offset) + np.asarray(x) @ np.asarray(body.rows)).reshape(-1, 3)
    full = measure(v - [0.0, v[model.template.floor_vertices, 1].min(), 0.0], names)
    # Their own evaluators (not looped), all in one program, and one reverse pass each: the
    # reference for both slot modes (the body's rows and offset do not depend on the mode).
    index, own = restricted_evaluator(names, model.template, evs["fast"].soles)
    rows3 = np.asarray(body.rows).reshape(len(x), -1, 3)[:, index]
    base = np.asarray(body.offset).reshape(-1, 3)[index]

    def measured(y):
        return own(base + jnp.tensordot(y, rows3, axes=1), body.density)

    value, grad = jax.jit(lambda y: (measured(y), jax.jacrev(measured)(y)))(x)
    active = jnp.asarray([True, False, True, False, True, False, True, True])
    for mode, ev in evs.items():
        assert set(ev.loops.names) == set(names) - {"stature"}
        data = fit_data(model, ev, fitter.settings)
        np.testing.assert_array_equal(np.asarray(data.rows), np.asarray(body.rows))
        vals, jac = jax.jit(lambda d, x, ev=ev: ev.values_and_jacobian(d, x, names))(data, x)
        masked = jax.jit(lambda d, x, a, ev=ev: ev.values_and_jacobian(d, x, names, a))(data, x, active)
        for i, name in enumerate(names):
            assert float(vals[i]) == pytest.approx(float(value[i]), abs=1e-10), (mode, name)
            assert float(vals[i]) == pytest.approx(float(full[name]), abs=1e-9), (mode, name)
            np.testing.assert_allclose(np.asarray(jac[i]), np.asarray(grad[i]), atol=1e-9, err_msg=f"{mode} {name}")
            on = bool(active[i])
            # To round-off: XLA may fuse a taut link's fan differently in the masked program.
            assert float(masked[0][i]) == pytest.approx(float(vals[i]) if on else 0.0, rel=1e-12, abs=0), (mode, name)
            np.testing.assert_allclose(np.asarray(masked[1][i]), np.asarray(jac[i]) * on, rtol=1e-12, atol=1e-15)


def test_default_solver_settles_in_few_steps_and_float32_uncertainty_matches(model):
    body = sample_population(1, seed=79).vertices[0]
    targets = {"stature": float(measure(body, "stature")["stature"])}
    fit64 = fit_measurements(model, targets, uncertainty_for=("chest", "inseam"))
    # A near-linear target: a few steps, not the 25-30 of an undamped start at step size 1.
    assert int(fit64.steps) <= 12
    with jax.enable_x64(False):
        fit32 = fit_measurements(model, targets, uncertainty_for=("chest", "inseam"))
    assert fit32.uncertainty["chest_circumference"].dtype == jnp.float32
    for name in ("chest_circumference", "inseam"):
        # float32 must not lose the prior's share of the uncertainty (a pseudo-inverse did).
        assert float(fit32.uncertainty[name]) == pytest.approx(float(fit64.uncertainty[name]), rel=0.05), name
        assert float(fit64.uncertainty[name]) > 1e-3, name  # the population spread, not the 1 mm tolerance


def test_uncertainty_from_the_solvers_last_jacobian_equals_a_fresh_one(model, small_population):
    # The default solver's last Jacobian is reused for the uncertainties; a solver that keeps
    # none (a minimiser) makes the fit linearise again. Both must give the same answer.
    body = small_population.vertices[7]  # of the model's own population: BFGS settles within 400 steps
    targets = {n: float(v) for n, v in measure(body, ["stature", "chest_circumference"]).items()}
    kept = fit_measurements(model, targets, uncertainty_for=("inseam", "weight"))
    fresh = fit_measurements(
        model, targets, uncertainty_for=("inseam", "weight"), solver=optx.BFGS(rtol=1e-10, atol=1e-10), max_steps=400
    )
    assert bool(kept.success) and bool(fresh.success)
    # LM stops at ~30 µm; the 64-direction hull walk leaves the chest a little flatter to BFGS (0.1 mm).
    np.testing.assert_allclose(np.asarray(fresh.vertices), np.asarray(kept.vertices), atol=2e-4)
    for name in ("inseam", "weight"):
        assert float(fresh.uncertainty[name]) == pytest.approx(float(kept.uncertainty[name]), rel=1e-3), name


def test_vmapped_masked_fit_equals_one_by_one_and_the_unmasked_fit(model):
    # On an accelerator a chunk of people is solved vmapped (each row's lax.cond then runs
    # both branches), on a CPU one by one; a row that is not a target must change nothing.
    # A small table keeps the compile short; fit_measurements uses every measurement.
    table = ("stature", "weight", "inseam", "chest_circumference")
    names = ("stature", "weight")
    fitter = Fitter(model, names, n_residual=10, residual_scale=0.3, uncertainty_for=("inseam",))
    ev = Evaluators(model, table)
    data = fit_data(model, ev, fitter.settings)
    one, _ = _batched(solve_fn(ev, table, fitter.settings, masked=True), 2)
    truth = measure(sample_population(3, seed=80).vertices, names)
    targets = np.zeros((3, len(table)))
    targets[:, :2] = np.stack([truth[n] for n in names], axis=1)
    tol, active = np.array([1e-3, 0.1, 1.0, 1.0]), np.array([True, True, False, False])
    vmapped = jax.jit(jax.vmap(one, in_axes=(None, None, None, 0)))(data, tol, active, targets[:, None])
    for i in range(3):
        single = jax.jit(one)(data, tol, active, targets[i : i + 1])
        for a, b in zip(vmapped, single, strict=True):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(b), rtol=1e-6, atol=1e-9)
    fit = fitter({n: truth[n] for n in names})
    np.testing.assert_allclose(fit.vertices, np.asarray(vmapped[0][:, 0]), atol=1e-9)
    assert fit.predicted["inseam"].shape == (3,)


def test_shared_programs_serve_every_target_set(model):
    # The shipped default: one solve over the whole table (the targets marked) and one
    # prediction program, kept in the program store. (The rest of this suite fits with
    # per_target_set programs, see conftest.) Two target sets share the programs and the
    # data (weight's cubic form included), and give the fits their own programs give.
    # Another spread set has a prediction program of its own and the same solve.
    kw = dict(n_residual=5, uncertainty_for=("inseam",))
    first = Fitter(model, ["weight"], programs="shared", **kw)
    second = Fitter(model, ["stature", "weight"], programs="shared", **kw)
    assert second.data is first.data and second.programs is first.programs
    targets = {"stature": 1.7, "weight": 70.0}
    fit = second(targets)
    alone = Fitter(model, ["stature", "weight"], programs="per_target_set", **kw)(targets)
    assert float(fit.achieved["weight"]) == pytest.approx(70.0, abs=0.1)
    np.testing.assert_allclose(fit.vertices, alone.vertices, atol=1e-7)
    assert float(fit.uncertainty["inseam"]) == pytest.approx(float(alone.uncertainty["inseam"]), rel=1e-5)
    for what in ("solve", "spread"):  # kept for the next process
        assert (compile_cache.program_dir() / f"{second.programs._store_key(what, 'one')}.jaxexport").is_file()
    other = Fitter(model, ["stature", "weight"], programs="shared", n_residual=5, uncertainty_for=("chest",))
    again = other(targets)
    assert other.programs is not second.programs
    assert other.programs.built["solve", "one"] is second.programs.built["solve", "one"]
    assert other.programs._store_key("solve", "one") == second.programs._store_key("solve", "one")
    np.testing.assert_array_equal(again.vertices, fit.vertices)
    assert float(again.uncertainty["chest"]) > 0


def test_step_ahead_stop_saves_the_confirming_step(model):
    # The default solver stops when the step it would take next is negligible, instead of
    # taking it to find that out: fewer steps, the same fit to well under the tolerances.
    body = sample_population(1, seed=82).vertices[0]
    names = ("stature", "chest_circumference", "natural_waist_circumference", "max_hip_circumference", "inseam")
    targets = {n: float(v) for n, v in measure(body, names).items()}
    # (Without the stop on a crawl, which test_a_crawl_stops_the_fit checks.)
    ahead = fit_measurements(model, targets, uncertainty_for=(), solver=FitLevenbergMarquardt(ftol=0.0))
    # The solver's tolerances are data: these two share one program (max_steps is its structure).
    taken = fit_measurements(
        model, targets, uncertainty_for=(), solver=FitLevenbergMarquardt(predicted_stop=False, ftol=0.0), max_steps=200
    )
    tight = FitLevenbergMarquardt(rtol=1e-5, atol=1e-5, predicted_stop=False, ftol=0.0)
    exact = fit_measurements(model, targets, uncertainty_for=(), solver=tight, max_steps=200)
    assert bool(ahead.success) and bool(exact.success)
    assert int(ahead.steps) < int(taken.steps)
    gap = np.linalg.norm(np.asarray(ahead.vertices) - np.asarray(exact.vertices), axis=-1)
    assert gap.max() < 1e-4  # 0.1 mm (measured: 0.02), against a per-vertex error of ~9 mm from the true body
    # The achieved values are those of the returned body (not of the point before it).
    again = measure(ahead.vertices, names)
    for n in names:
        assert float(again[n]) == pytest.approx(float(ahead.achieved[n]), abs=1e-6), n


def test_a_crawl_stops_the_fit(model):
    # Fitted to the whole tape set, this body's solve ends in damped steps that each lower the
    # loss by a fraction of a percent. Stopping at the first such step costs nothing that
    # matters: the targets are met as well, and the body is as close to the true one. (Measured
    # at 8ceeb26: 13 steps against 32, mean target error 0.659 against 0.690 mm, vertex error
    # from the true body 26.90 against 26.79 mm. The two bodies differ by up to 1.2 mm, along
    # directions the targets barely see, where the longer solve crawls: over seeds 83-88 the
    # two ends lay 0.05-1.9 mm apart at most, and the step counts moved by up to 17 with the
    # taut tapes' blend, so neither is asserted.) At the step tolerance these were measured
    # with, 3e-2: at the default 0.1 the tolerance test ends this solve before it crawls.
    body = sample_population(1, seed=83).vertices[0]
    targets = {n: float(v) for n, v in measure(body, TAPE_MEASURES).items()}
    tight = {"rtol": 3e-2, "atol": 3e-2}
    stopper = Fitter(model, TAPE_MEASURES, uncertainty_for=(), solver=FitLevenbergMarquardt(**tight))
    crawler = Fitter(model, TAPE_MEASURES, uncertainty_for=(), solver=FitLevenbergMarquardt(ftol=0.0, **tight))
    # The solver's tolerances are data: one program and one FitData's arrays serve both.
    assert crawler.programs is stopper.programs and crawler.data.rows is stopper.data.rows
    stopped, crawled = stopper(targets), crawler(targets)
    assert bool(stopped.success) and int(stopped.steps) < int(crawled.steps)

    def mean_error(fit):
        return np.mean([abs(float(fit.residuals[n])) for n in TAPE_MEASURES if n != "weight"])

    def from_truth(fit):
        return np.mean(np.linalg.norm(np.asarray(fit.vertices) - body, axis=-1))

    assert mean_error(stopped) <= mean_error(crawled) + 2e-5  # metres: at most 0.02 mm worse
    assert from_truth(stopped) == pytest.approx(from_truth(crawled), abs=3e-4)  # 0.3 mm of ~27 mm


def test_a_rejected_step_predicted_to_crawl_stops_the_solve():
    # A least-squares problem whose minimum is a kink, as a hull vertex makes in a fit: the
    # trust region shrinks towards it in rejected steps. Stopping at the first rejected step
    # the linearisation predicted to gain under ftol of the loss gives the same minimum to
    # well within ftol, in fewer steps (measured: 16 against 21, the loss 8e-6 apart). At the
    # step tolerance that was measured with, 3e-2: at the default 0.1 the tolerance test stops
    # both after 12 steps.
    rng = np.random.default_rng(229)
    a, c, k = rng.normal(size=(3, 2)), rng.normal(size=3), rng.uniform(1, 20, size=3)

    def residual(x, _):
        return jnp.concatenate([k * jnp.abs(a @ x - c) + a @ x, 0.3 * x])

    ends = {}
    for ahead in (True, False):
        solver = FitLevenbergMarquardt(crawl_ahead=ahead, rtol=3e-2, atol=3e-2)
        sol = optx.least_squares(residual, solver, jnp.zeros(2), max_steps=100, throw=False, options={"jac": "bwd"})
        assert sol.result == optx.RESULTS.successful
        ends[ahead] = (int(sol.stats["num_steps"]), float(0.5 * jnp.sum(residual(sol.value, None) ** 2)))
    assert ends[True][0] < ends[False][0]
    assert ends[True][1] == pytest.approx(ends[False][1], rel=1e-4)


def test_unexplained_sd_is_the_sd_of_the_global_mappings_residuals():
    # Independent check: regress PCA-like coefficients on correlated parameters and compare
    # with the spread of the regression's actual residuals.
    rng = np.random.default_rng(0)
    params = rng.normal(size=(4000, 5)) @ rng.normal(size=(5, 5))
    coeffs = params @ rng.normal(size=(5, 7)) + rng.normal(size=(4000, 7)) * np.arange(1, 8)
    gmap = fit_global(params, coeffs)
    fake_model = types.SimpleNamespace(global_map=gmap, cov_parameters=np.cov(params.T), pca_std=coeffs.std(axis=0))
    residual_sd = (coeffs - design_matrix(params) @ gmap.T).std(axis=0)
    np.testing.assert_allclose(unexplained_std(fake_model), residual_sd, rtol=1e-2)
    assert np.all(residual_sd < coeffs.std(axis=0))


def test_results_are_numpy_pytrees_and_throw_raises_on_a_failed_fit(model):
    fit = fit_measurements(model, {"stature": 1.7}, uncertainty_for=("inseam",))
    assert bool(fit.success) and fit.message == ""
    leaves = jax.tree_util.tree_leaves(fit)
    assert leaves and all(isinstance(a, np.ndarray) for a in leaves)
    same = jax.tree_util.tree_map(lambda a: a, fit)
    assert same.message == fit.message and np.array_equal(same.vertices, fit.vertices)
    # One step is too few to converge: the result says so, or raises when asked to.
    targets = {"stature": np.array([1.6, 1.9]), "chest": np.array([0.9, 1.2])}
    short = fit_measurements(model, targets, max_steps=1, uncertainty_for=())
    assert not short.success.any() and short.message.startswith("2 of 2 fits did not converge within 1 solver steps")
    with pytest.raises(SolveError, match="did not converge within 1 solver steps"):
        fit_measurements(model, targets, max_steps=1, uncertainty_for=(), throw=True)


def test_a_fitter_fits_its_own_targets_only(model):
    fitter = Fitter(model, ["stature", "waist"], uncertainty_for=())
    assert fitter.names == ("stature", "natural_waist_circumference")
    with pytest.raises(ValueError, match=r"this Fitter fits \['stature', 'natural_waist_circumference'\]"):
        fitter({"stature": 1.7})
    with pytest.raises(ValueError, match="no targets given"):
        Fitter(model, [])
    with pytest.raises(ValueError, match="mapping must be one of 'local', 'global'"):
        Fitter(model, ["stature"], mapping="pca")
    # The same model and settings share one set of compiled programs.
    assert Fitter(model, ["waist", "stature"], uncertainty_for=()).programs is not None
    assert Fitter(model, ["stature", "waist"], uncertainty_for=()).programs is fitter.programs


def test_pulled_back_gradient_is_the_dense_product_and_one_decision_per_batch():
    # A row's gradient is pulled back through its nonzero vertices only, with the dense
    # product as the fallback. Under vmap the choice must stay one lax.cond for the batch (a
    # batched predicate would run the dense product for every body), and give the dense
    # product's value for each body either way: all sparse, and with one body past SUPPORT.
    rng = np.random.default_rng(11)
    n_vert, n_bank, n_x = SUPPORT + 60, 400, 7
    bank_rows = jnp.asarray(rng.normal(size=(n_bank, 3, n_x)))
    index = jnp.asarray(rng.choice(n_bank, n_vert, replace=False).astype(np.int32))
    gv = np.zeros((3, n_vert, 3))
    for b, count in enumerate((5, SUPPORT, SUPPORT + 30)):
        gv[b, rng.choice(n_vert, count, replace=False)] = rng.normal(size=(count, 3))
    dense = np.einsum("bsc,scx->bx", gv, np.asarray(bank_rows)[np.asarray(index)])
    for batch in (gv[:2], gv):
        pulled = jax.vmap(_pulled_back, in_axes=(0, None, None))
        got = jax.jit(pulled)(jnp.asarray(batch), bank_rows, index)
        np.testing.assert_allclose(np.asarray(got), dense[: len(batch)], rtol=1e-12, atol=1e-12)
        assert "cond[" in str(jax.make_jaxpr(pulled)(jnp.asarray(batch), bank_rows, index))
