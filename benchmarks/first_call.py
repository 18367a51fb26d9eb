"""Time to first result: each case in a fresh Python process, with the default model cached.

Run: python benchmarks/first_call.py [--out benchmarks/results/first_call.json] [--skip-register]

A user's first call in a new process pays for imports, set-up, tracing and XLA compilation;
the other benchmarks time warm programs only. Each case here starts a new interpreter
(``subprocess``) and times, inside it, from before the import to after the result:

- ``import springjax`` alone, and up to a loaded default model;
- the first fit of five different target sets, one process each, by the previous path (a
  program per target set, ``solver=FitLevenbergMarquardt()``: a solver other than the default
  object still takes it) with one fresh compile cache shared by the five in turn; then by the
  shared programs (one solve over the whole measurement table, one prediction program): once
  with empty caches (the first fit ever, as when the default model is built), then the five
  sets with those caches; each also timed again in its process (warm);
- ``springjax fit`` with three targets, wall time of the whole command, with those caches: a
  set never used before, then the same set again;
- ``springjax demo`` run twice with one compile cache: the second is the warm figure;
- the first ``measure`` of the tape set and the first ``register`` of a simulated scan, each
  new to those caches, then again in a new process (the program store and the compilation
  cache hold them by then).

The children run as Python runs by default, writing and reading its bytecode cache
(``__pycache__``): ``PYTHONDONTWRITEBYTECODE`` is removed from their environment, where it is set
(as on the CI machines), since an installed package's modules are compiled once, at install or on
first import. With it set and no bytecode written before (an editable install), every process
compiles springjax's source again (about 0.2 s).
``springjax fit`` used before and ``springjax demo`` warm are each run three times; the median is
the figure, the range is printed beside it.

The figures are printed against the targets of the time-to-first-result issue: each first fit
≤ 2 s, ``springjax fit`` ≤ 6 s never used / ≤ 3 s used before, ``springjax demo`` warm ≤ 8 s.
The baseline is the first call itself against the same call warm, measured in the same run.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETS = {
    "stature, chest, waist": {"stature": 1.78, "chest": 1.00, "waist": 0.86},
    "stature, weight": {"stature": 1.65, "weight": 60.0},
    "stature, hips, inseam": {"stature": 1.70, "hips": 1.00, "inseam": 0.80},
    "chest, waist, hips, thigh": {"chest": 0.95, "waist": 0.80, "hips": 1.02, "thigh": 0.58},
    "stature, neck, upper arm, wrist, calf": {
        "stature": 1.82,
        "neck": 0.39,
        "upper_arm": 0.32,
        "wrist": 0.17,
        "calf": 0.38,
    },
}

# The child's code: times from before the import, prints one JSON line.
_FIT = """
import json, time
t0 = time.perf_counter()
import springjax as sj
t_import = time.perf_counter()
model = sj.load_default_model()
t_model = time.perf_counter()
from springjax.fit_solver import FitLevenbergMarquardt
fit = sj.fit_measurements(model, TARGETS, **KW)
t_first = time.perf_counter()
fit = sj.fit_measurements(model, TARGETS, **KW)
t_warm = time.perf_counter()
print(json.dumps({"import": t_import - t0, "model": t_model - t_import, "first_fit": t_first - t_model,
                  "warm_fit": t_warm - t_first, "success": bool(fit.success)}))
"""

_IMPORT = """
import json, time
t0 = time.perf_counter()
import springjax
print(json.dumps({"import": time.perf_counter() - t0}))
"""

_MEASURE = """
import json, time
t0 = time.perf_counter()
import springjax as sj
model = sj.load_default_model()
body = model.generate(model.mean_parameters)
t1 = time.perf_counter()
m = sj.measure(body)
float(m["stature"])
t2 = time.perf_counter()
m = sj.measure(body)
float(m["stature"])
print(json.dumps({"setup": t1 - t0, "first_measure": t2 - t1, "warm_measure": time.perf_counter() - t2}))
"""

_REGISTER = """
import json, time
t0 = time.perf_counter()
import springjax as sj
model = sj.load_default_model()
body = sj.sample_population(1, seed=5, start=3000).vertices[0]
scan = sj.simulate_scan(body, seed=1)
t1 = time.perf_counter()
result = sj.register(model.template, scan, model=model)
t2 = time.perf_counter()
print(json.dumps({"setup": t1 - t0, "first_register": t2 - t1, "success": bool(result.success)}))
"""


# The children's environment: Python's default bytecode caching (see the module docstring).
_BASE_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
REPEATS = 3


def child(code: str, env: dict | None = None) -> dict:
    """Run ``code`` in a fresh interpreter and return the JSON it prints last."""
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**_BASE_ENV, **(env or {})}, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"the child process failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def command(args: list[str], env: dict) -> float:
    """Wall seconds of one ``springjax`` command in a fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "springjax", *args],
        capture_output=True,
        text=True,
        env={**_BASE_ENV, **env},
        check=False,
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"springjax {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    return wall


def repeated(args: list[str], env: dict) -> tuple[float, list[float]]:
    """The median wall time of :data:`REPEATS` runs of a ``springjax`` command, and all of them."""
    walls = [command(args, env) for _ in range(REPEATS)]
    return statistics.median(walls), walls


def spread(walls: list[float]) -> str:
    return f"  (median of {len(walls)}: {min(walls):.2f}–{max(walls):.2f} s)"


def verdict(value: float, target: float) -> str:
    return f"{value:6.2f} s  (target ≤ {target:g} s: {'met' if value <= target else f'missed, {value / target:.1f}×'})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--skip-register", action="store_true", help="leave out the first register (about a minute)")
    args = ap.parse_args()
    results: dict = {}

    # Build or load the default model once, outside the timed processes.
    child("import springjax as sj, json; sj.load_default_model(); print(json.dumps({}))")

    imp = min(child(_IMPORT)["import"] for _ in range(3))
    results["import"] = imp
    print(f"import springjax                         {verdict(imp, 1.0)}")

    def fits(kind: str, env: dict, sets: list[str], kw: str = "{}") -> None:
        results[kind] = {}
        print(f"\nfirst fits, {kind}:")
        for label in sets:
            r = child(_FIT.replace("TARGETS", repr(SETS[label])).replace("KW", kw), env)
            results[kind][label] = r
            print(
                f"  {{{label}}}: {verdict(r['first_fit'], 2.0)}; warm {r['warm_fit'] * 1000:.1f} ms "
                f"({r['first_fit'] / r['warm_fit']:.0f}× the warm fit); "
                f"import {r['import']:.2f} s, model {r['model']:.2f} s"
            )

    with tempfile.TemporaryDirectory() as tmp:
        previous = {"JAX_COMPILATION_CACHE_DIR": str(Path(tmp) / "jax")}
        fits(
            "previous path, a program per target set (baseline)",
            previous,
            list(SETS),
            "{'solver': FitLevenbergMarquardt()}",
        )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = {"JAX_COMPILATION_CACHE_DIR": str(tmp / "jax")}
        fits("shared programs, empty caches (the first fit ever)", cache, list(SETS)[:1])
        fits("shared programs, those caches", cache, list(SETS))
        print()
        fit_args = ["fit", "--stature", "176cm", "--chest", "98cm", "--hips", "101cm", "--out", str(tmp / "me.obj")]
        never = command(fit_args, cache)
        before, befores = repeated(fit_args, cache)
        results["cli_fit"] = {"never_used": never, "used_before": before, "used_before_runs": befores}
        print(f"springjax fit, a set never used before   {verdict(never, 6.0)}")
        print(f"springjax fit, a set used before         {verdict(before, 3.0)}{spread(befores)}")
        demo_args = ["demo", "--out", str(tmp / "demo")]
        cold = command(demo_args, cache)
        warm, warms = repeated(demo_args, cache)
        results["cli_demo"] = {"first": cold, "warm": warm, "warm_runs": warms}
        print(f"springjax demo, first                    {cold:6.2f} s")
        print(f"springjax demo, warm                     {verdict(warm, 8.0)}{spread(warms)}")

        # A name set, and a register, new to these caches; then each again in a new process.
        for when in ("first", "again"):
            m = child(_MEASURE, cache)
            results[f"measure_{when}"] = m
            print(
                f"{when} measure (all measurements)".ljust(41)
                + f"{m['first_measure']:6.2f} s; warm {m['warm_measure'] * 1000:.1f} ms "
                f"({m['first_measure'] / m['warm_measure']:.0f}× the warm call)"
            )
        if not args.skip_register:
            for when in ("first", "again"):
                r = child(_REGISTER, cache)
                results[f"register_{when}"] = r
                print(
                    f"{when} register of a simulated scan".ljust(41)
                    + f"{r['first_register']:6.2f} s (success {r['success']})"
                )

    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
