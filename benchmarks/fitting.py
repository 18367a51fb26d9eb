"""Fitting to tape measurements on held-out bodies, against a one-shot linear prediction.

Run: python benchmarks/fitting.py [--n 500] [--out benchmarks/results/fitting.json]

Held-out bodies: sample_population(n, seed=0, start=3000) — bodies 3000.. of the default
population stream, never seen by the default model (trained on bodies 0..2999). For each,
three target sets: (a) the full tape-measure set, (b) stature + chest + waist + hip,
(c) stature + weight. Reported per set: MAE of the given targets (mm; kg for weight), MAE of
the tape measurements *not* given, per-vertex error against the true body (mm, centred),
convergence rate, time per person (batched). Baseline in the same run: the linear one-shot
prediction of the 23 semantic parameters from the given measurements (least squares on the
training population), generated with the global and the local mapping.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from springjax.fitting import fit_measurements
from springjax.measurements import MEASUREMENTS, TAPE_MEASURES, measure
from springjax.model import load_default_model
from springjax.population import sample_population

SETS = {  # the quick sets first, so their figures print while the full set runs
    "b_stature_chest_waist_hip": (
        "stature",
        "chest_circumference",
        "natural_waist_circumference",
        "max_hip_circumference",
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--train", type=int, default=600, help="training bodies used to fit the linear baseline")
    ap.add_argument("--out", default="benchmarks/results/fitting.json")
    args = ap.parse_args()
    model = load_default_model()
    test = sample_population(args.n, seed=0, start=3000).vertices
    truth = measure(test, TAPE_MEASURES)
    train = sample_population(args.train, seed=0).vertices
    train_m = measure(train, TAPE_MEASURES)
    train_f = np.asarray(model.measure(train))
    report = {}
    for label, names in SETS.items():
        targets = {n: truth[n] for n in names}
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
        fit_measurements(model, {n: truth[n][:1] for n in names}, uncertainty_for=())  # compile
        t0 = time.perf_counter()
        fit = fit_measurements(model, targets, uncertainty_for=())
        jax.block_until_ready(fit.vertices)
        dt = (time.perf_counter() - t0) / args.n
        got = measure(fit.vertices, TAPE_MEASURES)
        per_target = mae(got, truth, names)
        within = np.mean(
            [
                np.all(
                    [
                        abs(float(np.asarray(fit.residuals[n])[i])) * scale(n) <= (0.1 if scale(n) == 1 else 1.0)
                        for n in names
                    ]
                )
                for i in range(args.n)
            ]
        )
        rows["fit"] = {
            "given_mae": float(np.mean(list(per_target.values()))),
            "given_mae_per_target": per_target,
            "share_within_1mm_0.1kg": float(within),
            "unstated_mae": float(np.mean(list(mae(got, truth, unstated).values()))) if unstated else None,
            "vertex_mm": vertex_error(fit.vertices, test),
            "converged": float(np.mean(np.asarray(fit.converged))),
            "seconds_per_person_batched": dt,
        }
        report[label] = rows
        print(f"\n{label} ({len(names)} targets, {args.n} held-out bodies)")
        print(f"  {'method':<15} {'given MAE':>10} {'unstated MAE':>13} {'vertex mm':>10}")
        for k, r in rows.items():
            un = "—" if r["unstated_mae"] is None else f"{r['unstated_mae']:.2f}"
            print(f"  {k:<15} {r['given_mae']:10.3f} {un:>13} {r['vertex_mm']:10.2f}")
        print(
            f"  fit: converged {rows['fit']['converged']:.0%}, all targets within 1 mm / 0.1 kg on "
            f"{rows['fit']['share_within_1mm_0.1kg']:.0%} [target for (a): 95%], {dt * 1e3:.0f} ms per person batched "
            f"[target < 20 ms]"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
