"""Scale-out: batch registration and table fitting on Ray against the in-process loops.

Run: python benchmarks/scale.py [--scans 8] [--people 10000] [--out benchmarks/results/scale.json]
     [--skip-register] [--skip-table] [--skip-training]

Measured side by side in one run, with the default model (built once, cached) and JAX's
persistent compilation cache in the springjax cache folder, as the CLI has it:

- registration: the same ``--scans`` simulated scans (default scans of held-out population
  bodies, markerless) by today's serial ``register_many`` in this process, then on the engine
  with 1 and with 2 workers (a local Ray cluster started for each), as scans per minute of the
  whole run (compiling included; the serial run compiles first, so the engine's workers load
  what it compiled), with the engine's start-up (cluster and workers up) on its own;
- ``fit_table``: ``--people`` rows of tape measurements in cm (people resampled from 600
  population bodies' measurements with 1 cm / 1 kg noise; 60% give stature, chest, waist and
  hips, 30% stature and weight, 10% six measures; 1% bad rows), in this process and on the
  engine with 2 workers, as people per second, against the baseline: ``fit_measurements``
  in this process on the same rows, one batched call per target set, warm;
- training (``--train-sizes``, default 1,000, 3,000 and 10,000 bodies; ``--skip-training``
  leaves it out): ``SpringModel.train`` of a chunked dataset streamed (its chunks read one at
  a time, the deformations in a scratch file) against the same dataset loaded into memory,
  wall time and peak memory (RSS) in a fresh process each, and the two models' largest
  differences (PCA components up to sign; the mappings relative to their largest entry).
"""

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pcsv
import pyarrow.parquet as pq

import springjax as sj
from springjax.compile_cache import use_compile_cache
from springjax.scans import ScanSettings, simulate_scan, write_scan
from springjax.tables import read_people

SETS = {
    "stature, chest, waist, hips": (
        0.6, ["stature", "chest_circumference", "natural_waist_circumference", "hip_circumference"],
    ),
    "stature, weight": (0.3, ["stature", "weight"]),
    "six measures": (
        0.1,
        ["stature", "chest_circumference", "natural_waist_circumference", "hip_circumference", "inside_leg_length",
         "neck_circumference"],
    ),
}  # fmt: skip


def bench_register(model, n_scans: int, folder: Path) -> dict:
    template = sj.load_template()
    bodies = sj.sample_population(n_scans, seed=9090).vertices  # not the model's training bodies
    scans = folder / "scans"
    scans.mkdir()
    for i in range(n_scans):
        write_scan(
            scans / f"s{i}.ply", simulate_scan(np.asarray(bodies[i]), seed=i, settings=ScanSettings(markers=False))
        )
    rows = {}
    for label, workers in (("serial register_many (this process)", None), ("Ray, 1 worker", 1), ("Ray, 2 workers", 2)):
        out = folder / f"out-{workers}"
        t0 = time.perf_counter()
        if workers is None:
            sj.register_many(template, scans, out, model=model)
            startup = 0.0
        else:
            with sj.RayExecutor(workers) as ex:
                startup = ex.startup_seconds
                sj.register_many(template, scans, out, model=model, executor=ex)
        wall = time.perf_counter() - t0
        records = [json.loads(p.read_text()) for p in out.glob("*.registration.json")]
        rows[label] = {
            "wall_s": wall,
            "startup_s": startup,
            "scans_per_min": 60 * n_scans / wall,
            "succeeded": sum(r["success"] for r in records),
        }
        print(f"  {label}: {wall:.1f} s ({60 * n_scans / wall:.1f} scans/min; start-up {startup:.1f} s)", flush=True)
    base = rows["serial register_many (this process)"]["scans_per_min"]
    for r in rows.values():
        r["ratio_to_serial"] = r["scans_per_min"] / base
    return rows


def people_table(n: int, seed: int = 0) -> tuple[pa.Table, dict]:
    """``n`` rows of measurements in cm (weight in kg), and the rows of each target set."""
    pop = sj.sample_population(600, seed=seed + 1)
    names = sorted({nm for _, ns in SETS.values() for nm in ns})
    m = sj.measure(pop.vertices, names)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, 600, n)
    which = rng.choice(len(SETS), n, p=[share for share, _ in SETS.values()])
    cols: dict = {"id": [f"p{i:06d}" for i in range(n)]}
    groups = {}
    for nm in names:
        scale, unit = (1.0, "kg") if nm == "weight" else (100.0, "cm")
        v = np.asarray(m[nm], np.float64)[pick] * scale + rng.normal(0, 1.0, n)
        given = np.zeros(n, bool)
        for k, (_, ns) in enumerate(SETS.values()):
            if nm in ns:
                given |= which == k
        cols[f"{nm} [{unit}]"] = [f"{x:.1f}" if g else "" for x, g in zip(v, given, strict=True)]
    bad = rng.choice(n, n // 100, replace=False)
    for i in bad:
        cols["stature [cm]"][i] = "n/a?"
    for k, (label, _) in enumerate(SETS.items()):
        groups[label] = np.setdiff1d(np.flatnonzero(which == k), bad)
    return pa.table(cols), groups


def bench_table(model, n: int, folder: Path) -> dict:
    table, groups = people_table(n)
    path = folder / "people.csv"
    pcsv.write_csv(table, path)
    people = read_people(path)
    rows = {}
    # The baseline: one batched fit_measurements call per target set, warm (a first call each
    # loads the programs), on the same rows.
    t_base = 0.0
    for label, idx in groups.items():
        names = SETS[label][1]
        cols = [people.names.index(nm) for nm in names]
        targets = {nm: people.values[idx, c] for nm, c in zip(names, cols, strict=True)}
        sj.fit_measurements(model, {k: v[:2] for k, v in targets.items()})
        t0 = time.perf_counter()
        sj.fit_measurements(model, targets)
        t_base += time.perf_counter() - t0
    fitted = sum(len(i) for i in groups.values())
    rows["fit_measurements, batched per target set (baseline)"] = {"wall_s": t_base, "people_per_s": fitted / t_base}
    print(f"  baseline: {t_base:.1f} s ({fitted / t_base:.0f} people/s)", flush=True)
    for label, workers in (("fit_table, this process", None), ("fit_table, Ray, 2 workers", 2)):
        out = folder / f"fits-{workers}.parquet"
        t0 = time.perf_counter()
        if workers is None:
            sj.fit_table(model, path, out)
            startup = 0.0
        else:
            with sj.RayExecutor(workers) as ex:
                startup = ex.startup_seconds
                sj.fit_table(model, path, out, executor=ex)
        wall = time.perf_counter() - t0
        fits = pq.read_table(out, columns=["error", "success"])
        rows[label] = {
            "wall_s": wall,
            "startup_s": startup,
            "people_per_s": n / wall,
            "bad_rows": sum(bool(e) for e in fits.column("error").to_pylist()),
            "converged": int(sum(fits.column("success").to_pylist())),
        }
        print(f"  {label}: {wall:.1f} s ({n / wall:.0f} people/s; start-up {startup:.1f} s)", flush=True)
    base = rows["fit_measurements, batched per target set (baseline)"]["people_per_s"]
    for r in rows.values():
        r["ratio_to_baseline"] = r["people_per_s"] / base
    return rows


_TRAIN = """
import resource, sys, time
import springjax as sj
from springjax.dataset import load_dataset
data = load_dataset(sys.argv[1])
t0 = time.perf_counter()
bodies = data if sys.argv[2] == "streamed" else data.load()
model = sj.SpringModel.train(bodies, scratch=sys.argv[3])
print(time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)
model.save(sys.argv[4])
"""


def bench_training(sizes: list[int], folder: Path) -> dict:
    """Each size: a chunked dataset built once, then trained on in a fresh process streamed
    (chunk by chunk, deformations in a scratch file) and in memory (the dataset loaded whole),
    wall time (loading included) and peak RSS; the two models compared."""
    rows = {}
    for n in sizes:
        data = folder / f"bodies-{n}"
        t0 = time.perf_counter()
        sj.build_dataset(data, n, seed=0, chunk=250)
        print(f"  built {n} bodies in {time.perf_counter() - t0:.0f} s", flush=True)
        models = {}
        for mode in ("streamed", "in memory"):
            model = folder / f"model-{n}-{mode.replace(' ', '-')}.npz"
            cmd = [sys.executable, "-c", _TRAIN, str(data), mode, str(folder), str(model)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True)
            seconds, peak = map(float, out.stdout.split()[-2:])
            rows[f"{mode}, {n} bodies"] = {"train_s": seconds, "peak_rss_gb": peak, "per_body_ms": 1000 * seconds / n}
            models[mode] = sj.SpringModel.load(model)
            print(f"  {mode}, {n} bodies: {seconds:.0f} s ({1000 * seconds / n:.1f} ms/body), peak RSS {peak:.2f} GB",
                  flush=True)  # fmt: skip
        a, b = models["streamed"], models["in memory"]
        sign = np.sign((np.asarray(a.pca_basis) * np.asarray(b.pca_basis)).sum(axis=1, keepdims=True))
        diff = {"pca_basis": float(np.abs(np.asarray(a.pca_basis) * sign - np.asarray(b.pca_basis)).max())}
        for name in ("global_basis", "local_basis", "global_map"):
            x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
            diff[name] = float(np.abs(x - y).max() / np.abs(y).max())
        rows[f"streamed vs in memory, {n} bodies"] = diff
        print(f"  streamed vs in memory, {n} bodies: {diff}", flush=True)
        shutil.rmtree(data)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=8)
    ap.add_argument("--people", type=int, default=10_000)
    ap.add_argument("--out", default="benchmarks/results/scale.json")
    ap.add_argument("--skip-register", action="store_true")
    ap.add_argument("--skip-table", action="store_true")
    ap.add_argument("--skip-training", action="store_true")
    ap.add_argument("--train-sizes", default="1000,3000,10000")
    args = ap.parse_args()
    use_compile_cache()
    model = sj.load_default_model()
    report: dict = {"machine": f"{os.cpu_count()} CPU cores"}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def save():  # after each part, so that a long run that is stopped keeps what it measured
        report["maxrss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        out.write_text(json.dumps(report, indent=1))

    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_register:
            print(f"registration of {args.scans} markerless scans:", flush=True)
            (Path(tmp) / "reg").mkdir()
            report["register"] = bench_register(model, args.scans, Path(tmp) / "reg")
            save()
        if not args.skip_table:
            print(f"fit_table on {args.people} people:", flush=True)
            (Path(tmp) / "table").mkdir()
            report["fit_table"] = bench_table(model, args.people, Path(tmp) / "table")
            save()
        if not args.skip_training:
            print("training:", flush=True)
            (Path(tmp) / "train").mkdir()
            sizes = [int(x) for x in args.train_sizes.split(",")]
            report["training"] = bench_training(sizes, Path(tmp) / "train")
            save()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
