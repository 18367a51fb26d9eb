"""Fitting to tape measurements on held-out bodies, against a one-shot linear prediction.

Run: python benchmarks/fitting.py [--n 500] [--budget 64] [--extremes 48] [--against MODEL.npz]
        [--noisy 48] [--out benchmarks/results/fitting.json]

Held-out bodies: sample_population(n, seed=0, start=3000) — bodies 3000.. of the default
population stream, never seen by the default model (trained on bodies 0..2399 of that stream
and 600 heavier ones: springjax.population.sample_training_population). For each,
three target sets: (a) the full tape-measure set, (b) stature + chest + waist + hip,
(c) stature + weight. Reported per set: MAE of the given targets (mm; kg for weight), MAE of
the tape measurements *not* given, per-vertex error against the true body (mm, centred),
convergence rate, steps, calibration of the predicted uncertainties (unstated MAE / mean sd, and
the share of errors within 1 and 2 sd),
time per person (single warm, median of --single; batched, with and without uncertainties),
and for (a) also a tighter prior on fewer residual directions (K = 20, scale 0.3). Baseline in
the same run: the linear one-shot
prediction of the 23 semantic parameters from the given measurements (least squares on the
training population), generated with the global and the local mapping.

``--budget`` (the first 64 held-out bodies; 0 skips it): where the full set's batched time goes.
The full set fitted with the solver's step limit capped at 3, 4, 5, 6 and 8 steps and without a
cap (accuracy and time per person against the number of steps), and the set's measures that
are not tapes along the skin, and its tapes along the skin alone (steps and time per step).

``--noisy`` (48; 0 skips it): the full set fitted to the first held-out bodies' own values plus
tape errors of 5 and 10 mm sd (weight 0.5 and 1 kg), at the default 1 mm tolerance and at a
tolerance of the error: how close each fit comes to the true body.

``--extremes`` (48; 0 skips it): the full set fitted on that many of the sampler's heaviest and
thinnest bodies and on the held-out ones, by the default model and, with ``--against``, by a saved
model in the same run (e.g. the previous default: who each model fits worst, in BMI).
"""

import argparse
import json
import time
import warnings
from pathlib import Path

import jax
import numpy as np
from _builds import EXTREMES

from springjax.fitting import _CHUNK, Fitter, fit_measurements
from springjax.measurements import MEASUREMENTS, TAPE_MEASURES, measure
from springjax.model import SpringModel, load_default_model
from springjax.population import sample_population, sample_training_population

SETS = {  # the quick sets first, so their figures print while the full set runs
    "b_stature_chest_waist_hip": (
        "stature",
        "chest_circumference",
        "natural_waist_circumference",
        "hip_circumference",
    ),
    "c_stature_weight": ("stature", "weight"),
    "a_full_tape": TAPE_MEASURES,
}


def scale(name):
    return 1.0 if MEASUREMENTS[name].unit == "kg" else 1000.0  # kg stay kg, metres -> mm


def mae(pred, truth, names):
    return {n: float(np.mean(np.abs(np.asarray(pred[n]) - np.asarray(truth[n]))) * scale(n)) for n in names}


def vertex_error(v, truth):
    v, truth = np.asarray(v), np.asarray(truth)
    return float(
        np.linalg.norm((v - v.mean(1, keepdims=True)) - (truth - truth.mean(1, keepdims=True)), axis=-1).mean() * 1000
    )


VARIANTS = {  # the default call (K = 40, scale 1), and for the full set the former default
    "fit": {},
    "fit_k20_scale0.3": {"n_residual": 20, "residual_scale": 0.3},
}


def fit_row(model, names, unstated, truth, test, args, kwargs):
    n = args.n
    # With nothing left unstated (the full set) both calls are the same: time it once.
    calls = ({}, {"uncertainty_for": ()}) if unstated else ({},)
    # Compile first: one person, and one chunk of people (batches run in compiled chunks).
    for call in calls:
        fit_measurements(model, {k: truth[k][0] for k in names}, **call, **kwargs)
        jax.block_until_ready(fit_measurements(model, {k: truth[k][:_CHUNK] for k in names}, **call, **kwargs).vertices)
    singles, singles_plain = [], []
    for i in range(min(args.single, n)):
        for call, into in zip(calls, (singles, singles_plain), strict=False):
            t0 = time.perf_counter()
            jax.block_until_ready(fit_measurements(model, {k: truth[k][i] for k in names}, **call, **kwargs).vertices)
            into.append(time.perf_counter() - t0)
    # The same single fits through a Fitter the caller keeps (what a service fitting many people
    # does): the one-shot form's look-up and checks are its only extra cost.
    fitter = Fitter(model, names, **kwargs)
    kept = []
    for i in range(min(args.single, n)):
        t0 = time.perf_counter()
        jax.block_until_ready(fitter({k: truth[k][i] for k in names}).vertices)
        kept.append(time.perf_counter() - t0)
    if unstated:
        t0 = time.perf_counter()
        plain = fit_measurements(model, {k: truth[k] for k in names}, uncertainty_for=(), **kwargs)
        jax.block_until_ready(plain.vertices)
        dt_plain = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    fit = fit_measurements(model, {k: truth[k] for k in names}, **kwargs)
    jax.block_until_ready(fit.vertices)
    dt = (time.perf_counter() - t0) / n
    if not unstated:
        singles_plain, dt_plain = singles, dt
    got = measure(fit.vertices, TAPE_MEASURES)
    per_target = mae(got, truth, names)
    err, is_kg = _target_errors(fit.residuals, names)
    body_mae_ok, _ = _body_mae_ok(err, is_kg)
    geo_un = [k for k in unstated if scale(k) != 1.0]
    # (measures, bodies), mm
    un_err = np.array([np.abs(np.asarray(fit.predicted[k]) - np.asarray(truth[k])) * 1000 for k in geo_un])
    un_sd = np.array([np.asarray(fit.uncertainty[k]) * 1000 for k in geo_un])
    return {
        "given_mae": float(np.mean(list(per_target.values()))),
        "given_mae_per_target": per_target,
        "share_body_mae_within": float(body_mae_ok.mean()),
        "share_all_within": float(_all_within(err, is_kg).mean()),
        "worst_target_mm": float(err[:, ~is_kg].max()),
        "unstated_mae": float(np.mean(list(mae(got, truth, unstated).values()))) if unstated else None,
        "calibration": float(np.mean(un_err) / np.mean(un_sd)) if geo_un else float("nan"),
        # share of unstated errors within 1 and 2 predicted sd (0.68 / 0.95 if calibrated), overall
        # and per measurement
        "within_1sd": float(np.mean(un_err < un_sd)) if geo_un else float("nan"),
        "within_2sd": float(np.mean(un_err < 2 * un_sd)) if geo_un else float("nan"),
        "within_1sd_per_measure": {k: float(np.mean(e < s)) for k, e, s in zip(geo_un, un_err, un_sd, strict=True)},
        "vertex_mm": vertex_error(fit.vertices, test),
        "converged": float(np.mean(np.asarray(fit.success))),
        "mean_steps": float(np.mean(np.asarray(fit.steps))),
        "ms_single": 1e3 * float(np.median(singles)),
        "ms_single_no_uncertainty": 1e3 * float(np.median(singles_plain)),
        "ms_single_kept_fitter": 1e3 * float(np.median(kept)),
        "ms_batched": 1e3 * dt,
        "ms_batched_no_uncertainty": 1e3 * dt_plain,
        "settings": kwargs,
    }


def _target_errors(residuals, names):
    """(bodies, targets) absolute errors of a fit's given targets (mm; kg for weight), and which
    targets are in kg."""
    err = np.stack([np.abs(np.asarray(residuals[k])) * scale(k) for k in names], axis=1)
    return err, np.array([scale(k) == 1.0 for k in names])


def _body_mae_ok(err, is_kg):
    """Per body: whether the mean error of the targets in mm is <= 1 mm and weight within 0.1 kg,
    and that mean error."""
    body_mae = err[:, ~is_kg].mean(axis=1)
    return (body_mae <= 1.0) & np.all(err[:, is_kg] <= 0.1, axis=1), body_mae


def _all_within(err, is_kg):
    """Per body: whether every target is within its tolerance (1 mm; 0.1 kg for weight)."""
    return np.all(np.where(is_kg, err <= 0.1, err <= 1.0), axis=1)


def _timed_fit(model, targets, **kwargs):
    """A batched fit without uncertainties (compiled first on two people) and its time per person."""
    n = len(next(iter(targets.values())))
    fit_measurements(model, {k: v[:2] for k, v in targets.items()}, uncertainty_for=(), **kwargs)
    t0 = time.perf_counter()
    fit = fit_measurements(model, targets, uncertainty_for=(), **kwargs)
    jax.block_until_ready(fit.vertices)
    return fit, 1e3 * (time.perf_counter() - t0) / n


def budget(model, truth, n):
    """The full set's accuracy and batched time against a cap on the solver's steps, and the cost
    of its tapes along the skin (module docstring)."""
    names = SETS["a_full_tape"]
    targets = {k: np.asarray(truth[k])[:n] for k in names}
    caps = {}
    print(f"\nbudget: the full set on {n} held-out bodies, batched, without uncertainties")
    for cap in (3, 4, 5, 6, 8, None):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a capped fit warns that it did not converge
            fit, ms = _timed_fit(model, targets, **({} if cap is None else {"max_steps": cap}))
        ok, body_mae = _body_mae_ok(*_target_errors(fit.residuals, names))
        row = {"ms": ms, "mean_steps": float(np.mean(np.asarray(fit.steps))), "body_mae_mm": float(body_mae.mean()),
               "share_body_mae_within": float(ok.mean())}  # fmt: skip
        caps["none" if cap is None else str(cap)] = row
        print(f"  step limit {'none' if cap is None else cap:>4}: {row['mean_steps']:5.2f} steps, {ms:6.1f} ms per "
              f"person, per-body MAE {row['body_mae_mm']:.3f} mm, <= 1 mm on {row['share_body_mae_within']:.0%} "
              f"[target: 95% at <= 5 ms]")  # fmt: skip
    parts = {
        "not_along_the_skin": tuple(k for k in names if MEASUREMENTS[k].kind != "surface"),
        "along_the_skin": tuple(k for k in names if MEASUREMENTS[k].kind == "surface"),
    }
    split = {}
    for label, sub in parts.items():
        fit, ms = _timed_fit(model, {k: targets[k] for k in sub})
        steps = float(np.mean(np.asarray(fit.steps)))
        split[label] = {"targets": len(sub), "ms": ms, "mean_steps": steps, "ms_per_step": ms / steps}
        print(
            f"  {label} ({len(sub)} targets): {steps:.2f} steps, {ms:.1f} ms per person, {ms / steps:.2f} ms per step"
        )
    full = caps["none"]
    print(f"  the full set: {full['ms'] / full['mean_steps']:.2f} ms per step")
    return {"bodies": n, "step_limit": caps, "split": split}


FITTED_EXTREMES = ("heaviest", "thinnest")  # the builds a model trained on the population fits worst


def extremes(models: dict, n: int, held_out: np.ndarray, truth: dict) -> dict:
    """The full set fitted on ``n`` of the sampler's heaviest and ``n`` thinnest bodies (seed 31),
    and on the held-out population bodies (``held_out``, measured ``truth``), by each model: the
    people a model trained on the calibrated population alone fits worst. Per model and set, as
    :func:`fit_row` and :func:`budget` count them: the mean per-body MAE of the targets in mm, the
    share of bodies within 1 mm (weight within 0.1 kg), of bodies with every target within, the
    vertex error and the share flagged implausible."""
    sets = {"population": (held_out, truth)}
    for k in FITTED_EXTREMES:
        bodies = sample_population(n, seed=31, settings=EXTREMES[k]).vertices
        sets[k] = (bodies, measure(bodies, TAPE_MEASURES))
    names = list(TAPE_MEASURES)
    out: dict = {}
    print(f"\nthe full set on the sampler's extremes ({n} each, seed 31) and {len(held_out)} held-out bodies")
    for label, (bodies, m) in sets.items():
        bmi = np.asarray(m["weight"]) / np.asarray(m["stature"]) ** 2
        print(f"  {label}: BMI median {np.median(bmi):.1f} ({bmi.min():.1f}-{bmi.max():.1f})")
        for model_label, model in models.items():
            fit = Fitter(model, names, uncertainty_for=())({k: np.asarray(m[k]) for k in names})
            err, is_kg = _target_errors(fit.residuals, names)
            ok, body_mae = _body_mae_ok(err, is_kg)
            row = {
                "bmi_median": float(np.median(bmi)),
                "body_mae_mm": float(body_mae.mean()),
                "share_body_mae_within": float(ok.mean()),
                "share_all_within": float(_all_within(err, is_kg).mean()),
                "vertex_mm": vertex_error(fit.vertices, bodies),
                "share_implausible": float(np.mean(np.asarray(fit.implausible))),
            }
            out.setdefault(label, {})[model_label] = row
            print(
                f"    {model_label:<28} per-body MAE {row['body_mae_mm']:.3f} mm, "
                f"<= 1 mm on {row['share_body_mae_within']:.1%}, "
                f"every target within on {row['share_all_within']:.0%}, vertex {row['vertex_mm']:.2f} mm, "
                f"implausible {row['share_implausible']:.0%}"
            )
    return out


NOISE_MM = (5.0, 10.0)  # the tape errors the noisy part adds (sd, mm; weight: a tenth of it in kg)


def noisy(model, test, truth, n):
    """The full tape set fitted to each held-out body's own values plus N(0, σ²) errors, as tapes
    taken by hand carry, at the default 1 mm tolerance and at τ = σ: how close each fit comes to
    the true body (vertices, and every tape re-measured on the fit against the truth), steps,
    implausible share and batched time per person."""
    names = SETS["a_full_tape"]
    test, truth = test[:n], {k: np.asarray(truth[k], np.float64)[:n] for k in names}
    kg = {k: MEASUREMENTS[k].unit == "kg" for k in names}
    rng = np.random.default_rng(11)
    rows = {}
    print(f"\nnoisy: the full set on {n} held-out bodies, each target plus a N(0, sd^2) error, batched")
    for sigma in (0.0, *NOISE_MM):
        noise = {k: rng.normal(size=n) * sigma * (0.1 if kg[k] else 1e-3) for k in names}
        targets = {k: truth[k] + noise[k] for k in names}
        for tol in (None, sigma) if sigma else (None,):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit, ms = _timed_fit(model, targets, **({} if tol is None else {"tolerances": tol / 1000}))
            got = measure(fit.vertices, TAPE_MEASURES)
            row = {
                "vertex_mm": vertex_error(fit.vertices, test),
                "tapes_vs_truth_mm": float(np.mean([np.mean(np.abs(np.asarray(got[k]) - truth[k])) * 1000
                                                    for k in names if not kg[k]])),
                "mean_steps": float(np.mean(np.asarray(fit.steps))),
                "implausible": float(np.mean(np.asarray(fit.implausible))),
                "ms": ms,
            }  # fmt: skip
            key = f"sd {sigma:g} mm, tolerance {1 if tol is None else tol:g} mm"
            rows[key] = row
            print(f"  {key:<28}: vertices {row['vertex_mm']:6.2f} mm from the true body, tapes "
                  f"{row['tapes_vs_truth_mm']:5.2f} mm from its own, {row['mean_steps']:5.1f} steps, "
                  f"implausible {row['implausible']:.0%}, {ms:5.1f} ms per person")  # fmt: skip
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--train", type=int, default=600, help="training bodies used to fit the linear baseline")
    ap.add_argument("--single", type=int, default=20, help="bodies fitted one at a time for the single-fit time")
    ap.add_argument("--budget", type=int, default=64, help="bodies of the step-limit part (0: skip it)")
    ap.add_argument("--extremes", type=int, default=48, help="bodies of each extreme build fitted (0: skip)")
    ap.add_argument("--against", help="a saved model to fit the extremes with too, e.g. an earlier default")
    ap.add_argument("--noisy", type=int, default=48, help="bodies of the noisy-tapes part (0: skip it)")
    ap.add_argument("--out", default="benchmarks/results/fitting.json")
    args = ap.parse_args()
    model = load_default_model()
    test = sample_population(args.n, seed=0, start=3000).vertices
    truth = measure(test, TAPE_MEASURES)
    train = sample_training_population(args.train, seed=0).vertices  # the default model's mix
    train_m = measure(train, TAPE_MEASURES)
    train_f = np.asarray(model.measure(train))
    report = {}
    for label, names in SETS.items():
        unstated = [n for n in TAPE_MEASURES if n not in names]
        # baseline: f = W [m; 1], least squares on the training bodies, then generate
        x_tr = np.stack([np.asarray(train_m[n]) for n in names] + [np.ones(args.train)], axis=1)
        w, *_ = np.linalg.lstsq(x_tr, train_f, rcond=None)
        x_te = np.stack([np.asarray(truth[n]) for n in names] + [np.ones(args.n)], axis=1)
        rows = {}
        for mp in ("global", "local"):
            v = model.generate(x_te @ w, mapping=mp)
            got = measure(v, TAPE_MEASURES)
            rows[f"linear_{mp}"] = {
                "given_mae": float(np.mean(list(mae(got, truth, names).values()))),
                "unstated_mae": float(np.mean(list(mae(got, truth, unstated).values()))) if unstated else None,
                "vertex_mm": vertex_error(v, test),
            }
        for variant, kwargs in VARIANTS.items():
            if variant != "fit" and label != "a_full_tape":
                continue
            rows[variant] = fit_row(model, names, unstated, truth, test, args, kwargs)
        report[label] = rows
        print(f"\n{label} ({len(names)} targets, {args.n} held-out bodies)")
        print(f"  {'method':<22} {'given MAE':>10} {'unstated MAE':>13} {'vertex mm':>10}")
        for k, r in rows.items():
            un = "—" if r["unstated_mae"] is None else f"{r['unstated_mae']:.2f}"
            print(f"  {k:<22} {r['given_mae']:10.3f} {un:>13} {r['vertex_mm']:10.2f}")
        for k, r in rows.items():
            if not k.startswith("fit"):
                continue
            print(
                f"  {k}: converged {r['converged']:.0%}; per-body MAE of the given targets <= 1 mm (weight <= 0.1 kg) "
                f"on {r['share_body_mae_within']:.0%}, every target within on {r['share_all_within']:.0%} "
                f"[target for (a): 95%]; worst target error {r['worst_target_mm']:.2f} mm; "
                + (
                    f"unstated MAE / mean predicted sd {r['calibration']:.2f} (0.80 for a calibrated Gaussian), "
                    f"errors within 1 / 2 sd {r['within_1sd']:.2f} / {r['within_2sd']:.2f} (0.68 / 0.95); "
                    if r["unstated_mae"] is not None
                    else ""
                )
                + f"ms per person [targets: single < 100, batched < 20]: single warm {r['ms_single']:.1f} "
                f"({r['ms_single_no_uncertainty']:.1f} without uncertainties; a kept Fitter "
                f"{r['ms_single_kept_fitter']:.1f}, {r['ms_single_kept_fitter'] / r['ms_single']:.2f}x the one-shot), "
                f"batched {r['ms_batched']:.1f} "
                f"({r['ms_batched_no_uncertainty']:.1f} without); "
                f"mean steps {r['mean_steps']:.1f}"
            )
        report[label] = rows
    if args.budget:
        report["budget"] = budget(model, truth, min(args.budget, args.n))
    if args.noisy:
        report["noisy"] = noisy(model, test, truth, min(args.noisy, args.n))
    if args.extremes:
        models = {"default": model}
        if args.against:
            models[Path(args.against).name] = SpringModel.load(args.against)
        report["extremes"] = extremes(models, args.extremes, test, truth)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
