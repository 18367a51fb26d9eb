"""JAX measurements vs the trimesh/ConvexHull reference on population bodies; speed.

Run: python benchmarks/measurements.py [--n 100] [--out benchmarks/results/measurements.json]
Reports, per section measurement, the max and mean |JAX - reference| (mm) over n bodies
(target: within 1 mm), and the time of `measure` on the batch vs the reference loop.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import springjax as sj
from springjax._reference import reference_section
from springjax.measurements import MEASUREMENTS, measure
from springjax.population import sample_population


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--out", default="benchmarks/results/measurements.json")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    t = sj.load_template()
    v = sample_population(args.n, seed=123).vertices.astype(np.float64)
    names = [n for n, m in MEASUREMENTS.items() if m.plane is not None]
    jax.block_until_ready(measure(v, names))  # compile for this batch shape first
    t0 = time.perf_counter()
    got = {k: np.asarray(x) for k, x in measure(v, names).items()}
    jax_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = {n: np.zeros(args.n) for n in names}
    for i in range(args.n):
        for n in names:
            per, breadth, depth = reference_section(v[i], n, t)
            ref[n][i] = {"circumference": per, "breadth": breadth, "depth": depth}[MEASUREMENTS[n].kind]
    ref_s = time.perf_counter() - t0
    rows = {}
    print(f"{'measurement':<34} {'max mm':>8} {'mean mm':>8}")
    for n in names:
        err = np.abs(got[n] - ref[n]) * 1000
        rows[n] = {"max_mm": float(err.max()), "mean_mm": float(err.mean())}
        print(f"{n:<34} {err.max():8.4f} {err.mean():8.4f}")
    worst = max(r["max_mm"] for r in rows.values())
    print(
        f"\nworst max error {worst:.4f} mm over {args.n} bodies [target <= 1 mm: {'met' if worst <= 1 else 'MISSED'}]"
    )
    print(
        f"measure({args.n} bodies, {len(names)} sections): {jax_s:.2f} s; reference loop {ref_s:.1f} s "
        f"(ratio {jax_s / ref_s:.3f})"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "jax_s": jax_s, "reference_s": ref_s, "n": args.n}, indent=2))


if __name__ == "__main__":
    main()
