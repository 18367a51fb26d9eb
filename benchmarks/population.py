"""Population build speed, the population's shape statistics, and scan simulation figures.

Run: python benchmarks/population.py [--n 3000] [--scans 10] [--out benchmarks/results/population.json]

Figures (the issue's targets in brackets):
  * build time of an n-body dataset with `build_dataset` (n=3000: < 60 s), bodies per second;
    baseline in the same run: a per-target NumPy loop (body += w * target, sparse rows);
  * per sex: mean and sd of stature, chest, waist and hip circumference, min/max of the
    BMI-like ratio (volume x 1000 kg/m^3) / stature^2. The girths use a simple measure, the
    perimeter of the convex hull of a horizontal trimesh slice at a landmark's height through
    the listed parts (chest: upper torso at the bust point; waist: torso at the navel; hip:
    torso and thighs at the buttock point);
  * scan simulation time per scan (< 2 s), point counts and hole sizes.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

import springjax as sj
from springjax import mesh
from springjax.dataset import build_dataset, load_dataset
from springjax.population import SamplerSettings, load_generator, sample_parameters
from springjax.scans import ScanSettings, simulate_scan

GIRTHS = {
    "chest": ("nipple_l", ("upper_torso",)),
    "waist": ("omphalion", ("upper_torso", "lower_torso")),
    "hip": ("gluteal_l", ("lower_torso", "thigh_l", "thigh_r")),
}


def girth(v, faces, height):
    lines = trimesh.intersections.mesh_plane(trimesh.Trimesh(v, faces, process=False), [0, 1, 0], [0, height, 0])
    pts = lines.reshape(-1, 3)[:, [0, 2]]
    if len(pts) < 3:
        return np.nan
    hull = ConvexHull(pts)
    return float(hull.area)  # in 2-D, .area is the perimeter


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
    stature = v[:, :, 1].max(axis=1)
    a, b, c = (v[:, t.faces[:, k]].astype(np.float64) for k in range(3))
    volume = np.einsum("nij,nij->ni", a, np.cross(b, c)).sum(axis=1) / 6
    bmi = volume * 1000 / stature**2
    sub = {
        name: t.faces[np.isin(t.face_parts, [t.part_index(p) for p in parts])] for name, (_, parts) in GIRTHS.items()
    }
    girths = {
        name: np.array([girth(x, sub[name], x[t.landmarks[lm], 1]) for x in v]) for name, (lm, _) in GIRTHS.items()
    }
    report["summary"] = {}
    print(f"\npopulation n={args.n}, seed 0 (girths: convex hull of a horizontal slice)")
    print(
        f"{'sex':<7}{'n':>5}  {'stature (m)':>14}  {'chest (m)':>14}  {'waist (m)':>14}  {'hip (m)':>14}"
        f"  {'BMI-like min/max':>17}"
    )
    for s in ("female", "male"):
        k = pop.sex == s
        row = {"n": int(k.sum()), "stature": [float(stature[k].mean()), float(stature[k].std())]}
        for name in GIRTHS:
            row[name] = [float(np.nanmean(girths[name][k])), float(np.nanstd(girths[name][k]))]
        row["bmi_like"] = [float(bmi[k].min()), float(bmi[k].max()), float(bmi[k].mean())]
        report["summary"][s] = row
        cols = "  ".join(f"{row[x][0]:.3f} ± {row[x][1]:.3f}" for x in ("stature", *GIRTHS))
        print(f"{s:<7}{row['n']:>5}  {cols}  {row['bmi_like'][0]:7.1f} / {row['bmi_like'][1]:5.1f}")
    print(
        f"stature range {stature.min():.3f} – {stature.max():.3f} m; BMI-like range {bmi.min():.1f} – {bmi.max():.1f}"
    )
    report["stature_range"] = [float(stature.min()), float(stature.max())]
    report["bmi_like_range"] = [float(bmi.min()), float(bmi.max())]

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
