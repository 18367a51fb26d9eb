"""Registration of simulated raw scans: springjax against trimesh's NRICP, with markers and without,
in the template's pose and in the poses people stand in.

Run: python benchmarks/registration.py [--n 20] [--part all|rest|posed] [--skip-trimesh]
     [--out benchmarks/results/registration.json]

Bodies: sample_population(n, seed=0, start=4000) — never seen by the default model (trained
on bodies 0..2399 of that stream and 600 heavier ones, springjax.population.sample_training_population).
Scan i is a point cloud for even i and a mesh for odd i (the simulator's
defaults: ~145k points or ~45k vertices, holes at the armpits, crotch, head top and soles,
1 mm noise, up to 5° / 5 cm of rigid motion, 47 markers with 2 mm noise, or none).

Two parts:
* ``rest``: the bodies in the template's pose, upright (the simulator's default scans);
* ``posed``: the same bodies, each in a random standing pose
  (:func:`springjax.pose_sampling.sample_standing_poses`, seed 5), facing a random direction
  in a Y-up frame (i mod 4 in 0, 1) or a Z-up frame (i mod 4 in 2, 3).

Methods:
* ``springjax``: :func:`springjax.register` with the default model, given the markers;
* ``springjax_markerless``: the same scan with its markers removed (orientation, pose and
  shape from the points alone);
* ``springjax_template`` (rest part): without the shape model (the paper's route);
* ``trimesh_amberg`` / ``trimesh_sumner``: ``trimesh.registration.nricp_amberg`` and
  ``nricp_sumner`` with their default schedules, the markers as landmarks, starting from the
  template moved by the same marker similarity as springjax's stage 1, ``use_faces`` only for
  mesh scans (the posed part runs ``nricp_sumner``, the better of the two on the rest part).

Figures per method (mean over scans): per-vertex error against the ground truth (mean, p95,
mean over the vertices inside holes), point-to-surface (mean distance of the registered
vertices outside holes to the true, noise-free surface), the un-posed body's error against
the true rest body (median per scan after removing the mean offset: where a rest body stands
is a convention), wall time, and the share of scans reported ``success``; the ratios divide by
the trimesh method of the same part and run (lower is better for all). A non-body (a box of
points the size of a person) must come back ``success=False`` or be refused.
"""

import argparse
import dataclasses
import json
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import trimesh

from springjax.model import load_default_model
from springjax.population import sample_population
from springjax.pose_sampling import sample_standing_poses
from springjax.registration import _umeyama, register
from springjax.render import render_views
from springjax.scans import ScanSettings, simulate_scan
from springjax.skeleton import skeleton_for
from springjax.template import load_template

matplotlib.use("Agg")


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


PARTS = {
    "rest": ["springjax", "springjax_markerless", "springjax_template", "trimesh_amberg", "trimesh_sumner"],
    "posed": ["springjax_markerless", "springjax", "trimesh_sumner"],
}
TARGETS = {
    "rest": {"mean_mm": 2.0, "p95_mm": 6.0, "hole_mean_mm": 6.0, "point_to_surface_mm": 1.0, "seconds": 5.0},
    "posed": {"mean_mm": 3.0, "p95_mm": 8.0, "hole_mean_mm": 6.0, "seconds": 5.0},
}


def make_scan(part, i, body, pose):
    kind = "points" if i % 2 == 0 else "mesh"
    if part == "rest":
        return kind, simulate_scan(body, seed=i, settings=ScanSettings(kind=kind))
    up = "y" if i % 4 < 2 else "z"
    settings = ScanSettings(kind=kind, up=up, facing_deg=None)
    return f"{kind}/{up}", simulate_scan(body, seed=i, pose=pose, settings=settings)


def rest_error(res, scan):
    d = res.rest_vertices - scan.truth.rest_vertices
    return float(np.median(np.linalg.norm(d - d.mean(0), axis=1)) * 1000)


def non_body(template, model):
    """The surface of a person-sized box (0.5 × 1.75 × 0.3 m): must be refused or come back success=False."""
    rng = np.random.default_rng(0)
    half = np.array([0.25, 0.875, 0.15])
    p = rng.uniform(-half, half, size=(60_000, 3))
    axis = rng.integers(0, 3, size=len(p))
    p[np.arange(len(p)), axis] = half[axis] * rng.choice([-1.0, 1.0], size=len(p))
    p[:, 1] += half[1]
    try:
        res = register(template, p, model=model)
    except ValueError as err:
        return {"refused": True, "success": False, "message": str(err)}
    return {"refused": False, "success": bool(res.success), "message": res.message}


def picture(template, model, body, pose, path):
    """One posed, markerless, Z-up point-cloud scan (brought upright for drawing by the
    simulator's own rotation) beside its registration, front and side."""
    scan = simulate_scan(body, seed=7, pose=pose, settings=ScanSettings(up="z", facing_deg=None, markers=False))
    res = register(template, scan, model=model)
    tr = scan.truth
    upright = (scan.points - tr.translation) @ tr.rotation  # scan frame -> the body's own frame
    registered = (res.vertices - tr.translation) @ tr.rotation
    fig, axes = plt.subplots(1, 4, figsize=(12, 5.6))
    keep = np.random.default_rng(0).choice(len(upright), 12_000, replace=False)
    for ax, (i0, title) in zip(axes[:2], ((0, "scan, front"), (2, "scan, side")), strict=True):
        x = upright[keep, i0] if i0 == 0 else -upright[keep, 2]
        ax.scatter(x, upright[keep, 1], s=0.2, c="0.35")
        ax.set_title(title)
    render_views(list(axes[2:]), registered, template.faces, views=("front", "side"))
    axes[2].set_title("registered, front")
    axes[3].set_title("registered, side")
    for ax in axes:
        ax.set_aspect("equal")
        ax.axis("off")
    fig.suptitle(f"no markers, Z-up, facing {scan.meta['facing_deg']:.0f}°: registered in {res.seconds:.1f} s")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    print(f"wrote {path}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--part", choices=["all", "rest", "posed"], default="all")
    ap.add_argument("--skip-trimesh", action="store_true", help="springjax only (quick)")
    ap.add_argument("--skip-template", action="store_true", help="without the template-only row (quicker)")
    ap.add_argument("--out", default="benchmarks/results/registration.json")
    ap.add_argument("--picture", default="docs/images/registration_posed.png", help="'' for none")
    args = ap.parse_args()

    template = load_template()
    model = load_default_model()
    pop = sample_population(args.n, seed=0, start=4000)
    poses = sample_standing_poses(args.n, seed=5, skeleton=skeleton_for(template))
    # compile once outside the timings (a user registering many scans pays this once)
    warm = simulate_scan(np.asarray(pop.vertices[0]), seed=999, settings=ScanSettings(n_points=20_000))
    register(template, warm, model=model)
    register(template, dataclasses.replace(warm, markers={}), model=model)
    register(template, warm)
    parts = ["rest", "posed"] if args.part == "all" else [args.part]
    report = {"non_body": non_body(template, model)}
    print("non-body:", report["non_body"])
    for part in parts:
        methods = [m for m in PARTS[part] if not (args.skip_trimesh and m.startswith("trimesh"))]
        methods = [m for m in methods if not (args.skip_template and m == "springjax_template")]
        rows = {m: [] for m in methods}
        for i in range(args.n):
            kind, scan = make_scan(part, i, np.asarray(pop.vertices[i]), poses[i])
            for m in methods:
                t0 = time.perf_counter()
                rest = float("nan")
                if m.startswith("springjax"):
                    given = scan if m != "springjax_markerless" else dataclasses.replace(scan, markers={})
                    res = register(template, given, model=None if m == "springjax_template" else model)
                    v, ok = res.vertices, res.success
                    rest = rest_error(res, scan)
                else:
                    v, ok = run_trimesh(m.split("_")[1], template, scan), True
                dt = time.perf_counter() - t0
                row = {"scan": i, "kind": kind, "points": len(scan.points), "seconds": dt, "success": bool(ok),
                       "rest_median_mm": rest}  # fmt: skip
                row.update(figures(v, scan, template))
                rows[m].append(row)
                print(
                    f"{part} scan {i:2d} {kind:8s} {m:20s} mean {row['mean_mm']:6.2f}  p95 {row['p95_mm']:6.2f}  "
                    f"holes {row['hole_mean_mm']:6.2f}  p2s {row['point_to_surface_mm']:5.2f}  rest {rest:6.2f} mm  "
                    f"{dt:6.1f} s  {'ok' if ok else 'FAILED'}",
                    flush=True,
                )
        report[part] = summarise(part, methods, rows, args.n)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"wrote {out}")
    if args.picture:
        picture(template, model, np.asarray(pop.vertices[1]), poses[1], args.picture)


def summarise(part, methods, rows, n):
    keys = ["mean_mm", "p95_mm", "hole_mean_mm", "point_to_surface_mm", "rest_median_mm", "seconds"]
    summary = {m: {k: float(np.mean([r[k] for r in rows[m]])) for k in keys} for m in methods}
    for m in methods:
        summary[m]["worst_p95_mm"] = float(max(r["p95_mm"] for r in rows[m]))
        summary[m]["successes"] = int(sum(r["success"] for r in rows[m]))
    trimesh_rows = [m for m in methods if m.startswith("trimesh")]
    baseline = min(trimesh_rows, key=lambda m: summary[m]["mean_mm"]) if trimesh_rows else None
    print(f"\n{part}: {n} scans (mean over scans); baseline = {baseline or 'none'}")
    print("| method | " + " | ".join(keys) + " | success |")
    print("| --- |" + " --- |" * (len(keys) + 1))
    for m in methods:
        cells = []
        for k in keys:
            cell = f"{summary[m][k]:.2f}"
            if baseline and k != "rest_median_mm":
                cell += f" ({summary[m][k] / summary[baseline][k]:.2f}×)"
            cells.append(cell)
        print(f"| {m} | " + " | ".join(cells) + f" | {summary[m]['successes']}/{n} |")
    targets = TARGETS[part]
    main_method = "springjax" if part == "rest" else "springjax_markerless"
    met = {k: summary[main_method][k] <= v for k, v in targets.items()}
    print(
        f"{main_method} targets:", ", ".join(f"{k} <= {v}: {'met' if met[k] else 'MISSED'}" for k, v in targets.items())
    )
    return {"summary": summary, "baseline": baseline, "targets": targets, "met": met, "rows": rows}


if __name__ == "__main__":
    main()
