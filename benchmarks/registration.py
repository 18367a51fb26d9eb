"""Registration of simulated raw scans: springjax against trimesh's NRICP, same markers.

Run: python benchmarks/registration.py [--n 20] [--out benchmarks/results/registration.json]

Bodies: sample_population(n, seed=0, start=4000) — never seen by the default model (trained
on bodies 0..2999). Scan i is a point cloud for even i and a mesh for odd i (the simulator's
defaults: ~145k points or ~45k vertices, holes at the armpits, crotch, head top and soles,
1 mm noise, up to 5° / 5 cm of rigid motion, 47 markers with 2 mm noise).

Methods, each given the same markers:
* ``springjax``: :func:`springjax.register` with the default model (stages 1–3);
* ``springjax_template``: the same without the shape model (the paper's route: free-form
  rounds from the marker-aligned template);
* ``trimesh_amberg`` / ``trimesh_sumner``: ``trimesh.registration.nricp_amberg`` and
  ``nricp_sumner`` with their default schedules, the markers as landmarks, starting from the
  template moved by the same marker similarity as springjax's stage 1, ``use_faces`` only for
  mesh scans.

Figures per method (mean over scans): per-vertex error against the ground truth (mean, p95,
mean over the vertices inside holes), point-to-surface (mean distance of the registered
vertices outside holes to the true, noise-free surface), wall time; the ratios divide by the
better trimesh method of the same run (lower is better for all).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import trimesh

from springjax.model import load_default_model
from springjax.population import sample_population
from springjax.registration import _umeyama, register
from springjax.scans import ScanSettings, simulate_scan
from springjax.template import load_template


def figures(vertices, scan, template):
    tr = scan.truth
    truth = tr.source_vertices.astype(np.float64) @ tr.rotation.T + tr.translation
    err = np.linalg.norm(vertices - truth, axis=1) * 1000
    outside = ~tr.vertex_in_hole
    true_surface = trimesh.Trimesh(truth, template.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(true_surface, vertices[outside])
    return {
        "mean_mm": float(err.mean()),
        "p95_mm": float(np.percentile(err, 95)),
        "hole_mean_mm": float(err[tr.vertex_in_hole].mean()),
        "point_to_surface_mm": float(dist.mean() * 1000),
    }


def run_trimesh(kind, template, scan):
    names = sorted(scan.markers)
    idx = np.array([template.landmarks[k] for k in names])
    pos = np.stack([scan.markers[k] for k in names])
    s, r, t = _umeyama(template.vertices[idx], pos, with_scale=True)
    source = trimesh.Trimesh(s * template.vertices @ r.T + t, template.faces, process=False)
    if scan.faces is not None:
        target = trimesh.Trimesh(scan.points, scan.faces, process=False)
    else:
        target = trimesh.PointCloud(scan.points)
    fn = trimesh.registration.nricp_amberg if kind == "amberg" else trimesh.registration.nricp_sumner
    return np.asarray(
        fn(source, target, source_landmarks=idx, target_positions=pos, use_faces=scan.faces is not None),
        dtype=np.float64,
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--skip-trimesh", action="store_true", help="springjax only (quick)")
    ap.add_argument("--out", default="benchmarks/results/registration.json")
    args = ap.parse_args()

    template = load_template()
    model = load_default_model()
    pop = sample_population(args.n, seed=0, start=4000)
    methods = ["springjax", "springjax_template"] + ([] if args.skip_trimesh else ["trimesh_amberg", "trimesh_sumner"])
    rows = {m: [] for m in methods}
    # compile once outside the timings (a user registering many scans pays this once)
    register(
        template,
        simulate_scan(np.asarray(pop.vertices[0]), seed=999, settings=ScanSettings(n_points=20_000)),
        model=model,
    )
    register(template, simulate_scan(np.asarray(pop.vertices[0]), seed=999, settings=ScanSettings(n_points=20_000)))
    for i in range(args.n):
        kind = "points" if i % 2 == 0 else "mesh"
        scan = simulate_scan(np.asarray(pop.vertices[i]), seed=i, settings=ScanSettings(kind=kind))
        for m in methods:
            t0 = time.perf_counter()
            if m == "springjax":
                res = register(template, scan, model=model)
                v, ok = res.vertices, res.success
            elif m == "springjax_template":
                res = register(template, scan)
                v, ok = res.vertices, res.success
            else:
                v, ok = run_trimesh(m.split("_")[1], template, scan), True
            dt = time.perf_counter() - t0
            row = {"scan": i, "kind": kind, "points": len(scan.points), "seconds": dt, "success": bool(ok)}
            row.update(figures(v, scan, template))
            rows[m].append(row)
            print(
                f"scan {i:2d} {kind:6s} {m:18s} mean {row['mean_mm']:6.2f}  p95 {row['p95_mm']:6.2f}  "
                f"holes {row['hole_mean_mm']:6.2f}  p2s {row['point_to_surface_mm']:5.2f} mm  {dt:6.1f} s",
                flush=True,
            )

    keys = ["mean_mm", "p95_mm", "hole_mean_mm", "point_to_surface_mm", "seconds"]
    summary = {m: {k: float(np.mean([r[k] for r in rows[m]])) for k in keys} for m in methods}
    for m in methods:
        summary[m]["worst_p95_mm"] = float(max(r["p95_mm"] for r in rows[m]))
        summary[m]["success_rate"] = float(np.mean([r["success"] for r in rows[m]]))
    baseline = None
    if not args.skip_trimesh:
        baseline = min(("trimesh_amberg", "trimesh_sumner"), key=lambda m: summary[m]["mean_mm"])
    targets = {"mean_mm": 2.0, "p95_mm": 6.0, "hole_mean_mm": 6.0, "point_to_surface_mm": 1.0, "seconds": 5.0}
    print(f"\n{args.n} scans (mean over scans); baseline = {baseline or 'none'}")
    print("| method | " + " | ".join(keys) + " |")
    print("| --- |" + " --- |" * len(keys))
    for m in methods:
        cells = []
        for k in keys:
            cell = f"{summary[m][k]:.2f}"
            if baseline:
                cell += f" ({summary[m][k] / summary[baseline][k]:.2f}×)"
            cells.append(cell)
        print(f"| {m} | " + " | ".join(cells) + " |")
    met = {k: summary["springjax"][k] <= v for k, v in targets.items()}
    print("springjax targets:", ", ".join(f"{k} <= {v}: {'met' if met[k] else 'MISSED'}" for k, v in targets.items()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"summary": summary, "baseline": baseline, "targets": targets, "met": met,
                               "rows": rows}, indent=1))  # fmt: skip
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
