"""The paper's Table II, the 23 x 23 leakage matrices, held-out accuracy, and model speed.

Run: python benchmarks/paper_table2.py [--large 3000] [--small 114] [--out benchmarks/results/table2.json]

* Table II: on the mean body, +5 cm calf circumference, regenerated with Global and Local
  mapping; every semantic parameter re-measured; offsets in cm, paper layout first.
  Paper: Global 0.70 / 5.04 / -0.39 / -0.10 / 0.65 / 0.46 / -0.12 / -0.10,
         Local  0.04 / 5.02 /  0    /  0    /  0    /  0    /  0    /  0.01.
* Leakage: the same for each of the 23 parameters (+ one training sd of that parameter,
  reported per cm of intended change), as a heat map in docs/images/leakage.png.
* Held-out accuracy: train on the first 90% of the large population, generate the other
  10% from their measured parameters, per-vertex error (centred) and per-parameter error.
* Speed: training time (target < 2 min for 3000), one body (< 0.2 ms) and 1000 (< 30 ms).
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from springjax.experiments import PAPER_TABLE2, TABLE2_COLUMNS, TABLE2_SHORT, adjacent_parameters, leakage_matrix
from springjax.experiments import table2 as table2_offsets
from springjax.model import SpringModel
from springjax.population import sample_population


def table(model, label, report):
    names = model.parameter_names
    offsets = table2_offsets(model)
    out = {}
    for mp in ("global", "local"):
        out[mp] = {n: 100 * x for n, x in offsets[mp].items()}
        lay = [out[mp][n] for n in TABLE2_COLUMNS]
        rest = [n for n in names if n not in TABLE2_COLUMNS]
        print(f"{label} {mp:<6} " + " ".join(f"{s}={x:+.2f}" for s, x in zip(TABLE2_SHORT, lay, strict=True)))
        print(
            f"{'':>{len(label)}} {'':<6} paper  "
            + " ".join(f"{s}={x:+.2f}" for s, x in zip(TABLE2_SHORT, PAPER_TABLE2[mp], strict=True))
        )
        print(f"{'':>{len(label)}} {'':<6} rest   " + " ".join(f"{n[:10]}={out[mp][n]:+.2f}" for n in rest))
        far = [abs(out[mp][n]) for n in names if not adjacent_parameters(model, "calf_circumference", n)]
        out[mp + "_max_nonadjacent_cm"] = max(far)
        print(
            f"{'':>{len(label)}} {'':<6} edited {out[mp]['calf_circumference']:.2f} cm; max |offset| on non-adjacent "
            f"parts {max(far):.3f} cm"
        )
    report[label] = out


def leakage(model):
    return {mp: leakage_matrix(model, mp) for mp in ("global", "local")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--large", type=int, default=3000)
    ap.add_argument("--small", type=int, default=114)
    ap.add_argument("--out", default="benchmarks/results/table2.json")
    ap.add_argument("--image", default="docs/images/leakage.png")
    args = ap.parse_args()
    report = {}
    pop = sample_population(args.large, seed=0)
    t0 = time.perf_counter()
    large = SpringModel.train(pop, on_progress=lambda m: print("  ", m))
    train_s = time.perf_counter() - t0
    report["train_s"] = train_s
    report["train_stages_s"] = large.info["times"]
    print(
        f"training on {args.large} bodies: {train_s:.1f} s [target < 120 s: {'met' if train_s < 120 else 'MISSED'}] "
        f"{ {k: round(v, 1) for k, v in large.info['times'].items()} }"
    )
    small = SpringModel.train(pop.vertices[: args.small])
    raw_large = SpringModel.train(pop, calibrate=False)
    raw_small = SpringModel.train(pop.vertices[: args.small], calibrate=False)
    print("\nTable II, the paper's plain least-squares mappings (calibrate=False):")
    table(raw_large, f"n={args.large} paper-faithful", report)
    table(raw_small, f"n={args.small} paper-faithful", report)
    print("\nTable II, springjax's calibrated mappings (the default):")
    table(large, f"n={args.large} calibrated", report)
    table(small, f"n={args.small} calibrated", report)

    # speed of generation
    gen1 = jax.jit(lambda f: large.generate(f))
    f1 = large.mean_parameters
    fb = jnp.tile(f1, (1000, 1))
    for fn, x, n in ((gen1, f1, 1), (gen1, fb, 1000)):
        jax.block_until_ready(fn(x))
        times = []
        for _ in range(50 if n == 1 else 10):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x))
            times.append(time.perf_counter() - t0)
        best = min(times)
        target = 0.2e-3 if n == 1 else 30e-3
        report[f"generate_{n}_s"] = best
        print(
            f"generate {n} bod{'y' if n == 1 else 'ies'}: {best * 1e3:.3f} ms [target < {target * 1e3:g} ms: "
            f"{'met' if best < target else 'MISSED'}]"
        )

    mats = {f"n={args.large}": leakage(large), f"n={args.small}": leakage(small)}
    fig, axes = plt.subplots(2, 2, figsize=(14, 13))
    for r, (label, mm) in enumerate(mats.items()):
        for c, mp in enumerate(("global", "local")):
            ax = axes[r, c]
            im = ax.imshow(np.abs(mm[mp]), vmin=0, vmax=1, cmap="magma_r")
            ax.set_title(f"{mp} mapping, {label}: |change| per unit of intended change")
            ax.set_xticks(range(23), large.parameter_names, rotation=90, fontsize=6)
            ax.set_yticks(range(23), [f"edit {n}" for n in large.parameter_names], fontsize=6)
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    Path(args.image).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.image, dpi=90)
    report["leakage"] = {k: {mp: m.tolist() for mp, m in v.items()} for k, v in mats.items()}
    off = {k: {mp: float(np.abs(m - np.diag(np.diag(m))).mean()) for mp, m in v.items()} for k, v in mats.items()}
    diag = {k: {mp: float(np.diag(m).mean()) for mp, m in v.items()} for k, v in mats.items()}
    print(f"leakage heat map -> {args.image}; mean |off-diagonal| {off}; mean diagonal (1 = exact) {diag}")
    report["leakage_summary"] = {"mean_abs_offdiag": off, "mean_diag": diag}

    # held-out accuracy
    n_train = int(0.9 * args.large)
    held = SpringModel.train(pop.vertices[:n_train])
    test = pop.vertices[n_train:]
    f_true = held.measure(test)
    acc = {}
    for mp in ("global", "local"):
        errs_v, errs_p = [], []
        for a in range(0, len(test), 100):
            v = held.generate(f_true[a : a + 100], mapping=mp)
            t = test[a : a + 100]
            errs_v.append(
                np.linalg.norm((v - v.mean(1, keepdims=True)) - (t - t.mean(1, keepdims=True)), axis=-1).mean(1)
            )
            errs_p.append(np.abs(np.asarray(held.measure(v)) - np.asarray(f_true[a : a + 100])))
        ev, ep = np.concatenate(errs_v) * 1000, np.concatenate(errs_p) * 1000
        acc[mp] = {
            "vertex_mean_mm": float(ev.mean()),
            "param_mae_mm": float(ep.mean()),
            "param_mae_per_parameter_mm": {n: float(x) for n, x in zip(held.parameter_names, ep.mean(0), strict=True)},
        }
        print(
            f"held-out ({len(test)} bodies, trained on {n_train}) {mp}: per-vertex {ev.mean():.2f} mm, "
            f"parameter MAE {ep.mean():.2f} mm (worst {held.parameter_names[int(ep.mean(0).argmax())]} "
            f"{ep.mean(0).max():.2f} mm)"
        )
    report["held_out"] = acc
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
