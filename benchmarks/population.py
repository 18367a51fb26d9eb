"""Population build speed, the population against a survey of adults, and scan simulation figures.

Run: python benchmarks/population.py [--n 3000] [--scans 10] [--out benchmarks/results/population.json]

Figures (the issue's targets in brackets):
  * build time of an n-body dataset with `build_dataset` (n=3000: < 60 s), bodies per second;
    baseline in the same run: a per-target NumPy loop (body += w * target, sparse rows);
  * per sex: mean and sd of stature, weight, chest, waist (at the navel), hip and thigh, taken
    with `springjax.measure` as the survey defines them, beside the survey's (ANSUR II,
    `springjax.population.ANSUR_II`): each mean within 0.25 survey sd [target], each sd ratio
    in 0.85-1.15 [target];
  * per sex: the 1st-99th percentile of BMI (weight / stature^2) beside the survey's, which is a
    normal approximation from the survey's means, sds and stature-weight correlation (the
    survey's own BMI percentiles are not typed in);
  * the share of sampled bodies that failed `body_problems` and were drawn again;
  * how far the phenotype space extrapolates: per sex, the weight variable swept past
    MakeHuman's max corner (x = 1) to 3, with the four girth edits at 0 and at +1; per body the
    BMI reached, `body_problems`, and the vertices inside another part of the body (generalized
    winding number > 1.2, libigl: self-intersection, e.g. thighs or arm and torso merging).
    The template's topology is kept, so every body is as watertight as the template;
  * scan simulation time per scan (< 2 s), point counts and hole sizes.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import igl
import numpy as np

import springjax as sj
from springjax import mesh
from springjax.dataset import build_dataset, load_dataset
from springjax.population import (
    ANSUR_II,
    ANSUR_II_STATURE_WEIGHT_CORRELATION,
    CALIBRATED,
    SamplerSettings,
    body_problems,
    load_generator,
    sample_parameters,
)
from springjax.scans import ScanSettings, simulate_scan


def extrapolation(t, gen):
    """BMI, validity and self-intersection of bodies past the max-weight corner (see the docstring)."""
    faces = t.faces.astype(np.int64)
    girths = [name for name, _, _ in CALIBRATED["female"].girth_edits]
    rows = []
    print("\nextrapolation of the weight variable (age 25, average muscle and height):")
    for sex, gender in (("female", 0.0), ("male", 1.0)):
        for edits in (0.0, 1.0):
            e = gen.edits_from_dict(dict.fromkeys(girths, edits))
            for x in (1.0, 1.5, 2.0, 2.5, 3.0):
                ph = np.array([[gender, 0.5, 0.5, 1.0, 0.5, 0.5, 1 / 3, 1 / 3, 1 / 3, 0.5, 0.5]])
                w1 = gen.weights(ph, e)
                ph[0, 3] = 0.5
                w = w1 + (x - 1.0) * 2.0 * (w1 - gen.weights(ph, e))  # the weight variable's own extrapolation
                v = gen.bodies_from_weights(w)[0].astype(np.float64)
                m = sj.measure(v, ["stature", "weight"])
                bmi = float(m["weight"]) / float(m["stature"]) ** 2
                inward = v - 1e-4 * mesh.vertex_normals(v, t.faces)
                inside = int((igl.fast_winding_number(v, faces, inward) > 1.2).sum())
                problem = body_problems(v, t)[0]
                rows.append(
                    {"sex": sex, "girth_edits": edits, "weight_x": x, "bmi": bmi, "inside": inside, "problems": problem}
                )
                print(
                    f"  {sex:<6} girth edits {edits:+.0f}  weight x={x:.1f}: BMI {bmi:5.1f}, {inside:4d} vertices "
                    f"inside another part, {problem or 'passes body_problems'}"
                )
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--scans", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/results/population.json")
    args = ap.parse_args()
    t = sj.load_template()
    gen = load_generator()  # built (or read from the cache) once, outside the timing
    report = {}

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        build_dataset(Path(tmp) / "pop.npz", args.n, seed=0)
        build_s = time.perf_counter() - t0
        pop = load_dataset(Path(tmp) / "pop.npz")
    # Baseline: the same bodies' arithmetic as a per-target sparse loop, on 100 bodies.
    m = min(100, args.n)
    ph, ed, _, _ = sample_parameters(np.arange(m), 0, SamplerSettings(), gen.modifiers)
    w = gen.weights(ph, ed)
    targets = gen.targets.tocsr()
    t0 = time.perf_counter()
    for i in range(m):
        body = gen.base.copy()
        for j in np.flatnonzero(w[i]):
            row = targets.getrow(j)
            body[row.indices] += w[i, j] * row.data
    loop_s = (time.perf_counter() - t0) / m * args.n
    report["build"] = {
        "n": args.n,
        "seconds": build_s,
        "bodies_per_s": args.n / build_s,
        "sparse_loop_estimate_s": loop_s,
    }
    print(
        f"build_dataset({args.n}): {build_s:.1f} s = {args.n / build_s:.0f} bodies/s "
        f"[target < 60 s: {'met' if build_s < 60 else 'MISSED'}]; a per-target sparse loop would take "
        f"~{loop_s:.0f} s (ratio {build_s / loop_s:.3f})"
    )

    v = pop.vertices
    names = tuple(ANSUR_II["female"])
    m = {k: np.asarray(x, dtype=np.float64) for k, x in sj.measure(v, names).items()}
    bmi = m["weight"] / m["stature"] ** 2
    report["summary"] = {}
    report["resampled"] = {"bodies": int((pop.resampled > 0).sum()), "draws": int(pop.resampled.sum())}
    print(f"\npopulation n={args.n}, seed 0, against ANSUR II (survey mean ± sd; gap in survey sds, sd ratio)")
    missed = []
    for s in ("female", "male"):
        k = pop.sex == s
        row = {"n": int(k.sum())}
        print(f"  {s} ({k.sum()} bodies)")
        for name, (mu, sd) in ANSUR_II[s].items():
            x = m[name][k]
            gap = None if sd is None else (x.mean() - mu) / sd
            ratio = None if sd is None else x.std(ddof=1) / sd
            row[name] = {"mean": x.mean(), "sd": x.std(ddof=1), "survey": [mu, sd], "gap_sd": gap, "sd_ratio": ratio}
            if sd is None:
                print(f"    {name:<34} {x.mean():7.3f} ± {x.std(ddof=1):.3f}   survey {mu:7.3f} (sd not typed in)")
                continue
            ok = abs(gap) <= 0.25 and 0.85 <= ratio <= 1.15
            missed += [] if ok else [f"{s} {name}"]
            print(
                f"    {name:<34} {x.mean():7.3f} ± {x.std(ddof=1):.3f}   survey {mu:7.3f} ± {sd:.3f}   "
                f"gap {gap:+.2f} sd, sd ratio {ratio:.2f} {'' if ok else ' MISSED'}"
            )
        rng = np.random.default_rng(0)
        (ms, ss), (mw, sw) = ANSUR_II[s]["stature"], ANSUR_II[s]["weight"]
        r = ANSUR_II_STATURE_WEIGHT_CORRELATION[s]
        z = rng.standard_normal((2, 200_000))
        st, wt = ms + ss * z[0], mw + sw * (r * z[0] + np.sqrt(1 - r**2) * z[1])
        survey_bmi = np.percentile(wt / st**2, [1, 99])
        ours = np.percentile(bmi[k], [1, 99])
        row["bmi_p1_p99"] = ours.tolist()
        row["survey_bmi_p1_p99_normal_approx"] = survey_bmi.tolist()
        row["stature_p1_p99"] = np.percentile(m["stature"][k], [1, 99]).tolist()
        print(
            f"    BMI 1st-99th percentile {ours[0]:.1f}-{ours[1]:.1f}; survey (normal approx.) "
            f"{survey_bmi[0]:.1f}-{survey_bmi[1]:.1f}; range {bmi[k].min():.1f}-{bmi[k].max():.1f}"
        )
        report["summary"][s] = row
    verdict = "all met" if not missed else "MISSED: " + ", ".join(missed)
    print(f"  targets (means within 0.25 sd, sd ratios 0.85-1.15): {verdict}")
    print(
        f"  resampled: {report['resampled']['bodies']} of {args.n} bodies failed body_problems at first "
        f"({100 * report['resampled']['bodies'] / args.n:.2f}%), {report['resampled']['draws']} redraws in all"
    )
    report["bmi_range"] = [float(bmi.min()), float(bmi.max())]

    report["extrapolation"] = extrapolation(t, gen)

    scans = []
    for kind in ("points", "mesh"):
        for i in range(args.scans):
            t0 = time.perf_counter()
            s = simulate_scan(v[i], seed=i, settings=ScanSettings(kind=kind))
            dt = time.perf_counter() - t0
            area = mesh.face_areas(v[i].astype(np.float64), t.faces)
            holes = s.truth.vertex_in_hole
            scans.append(
                {
                    "kind": kind,
                    "seconds": dt,
                    "points": len(s.points),
                    "faces": 0 if s.faces is None else len(s.faces),
                    "hole_area_m2": float(area[holes[t.faces].all(axis=1)].sum()),
                    "hole_vertices": int(holes.sum()),
                    "near_hole_points": int(s.truth.near_hole.sum()),
                }
            )
    report["scans"] = scans
    print("\nscan simulation (per scan):")
    for kind in ("points", "mesh"):
        rows = [r for r in scans if r["kind"] == kind]
        sec = [r["seconds"] for r in rows]
        print(
            f"  {kind:<6} {np.mean(sec):.2f} s mean, {max(sec):.2f} s max [target < 2 s: "
            f"{'met' if max(sec) < 2 else 'MISSED'}]; {np.mean([r['points'] for r in rows]):,.0f} points"
            + (f", {np.mean([r['faces'] for r in rows]):,.0f} faces" if kind == "mesh" else "")
            + f"; holes {np.mean([r['hole_area_m2'] for r in rows]) * 1e4:.0f} cm² over "
            f"{np.mean([r['hole_vertices'] for r in rows]):.0f} template vertices; "
            f"{np.mean([r['near_hole_points'] for r in rows]):.0f} samples by a hole edge"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
