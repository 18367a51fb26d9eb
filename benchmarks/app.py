"""How fast the browser page (``springjax app``) can follow a moving slider.

Run: python benchmarks/app.py [--out benchmarks/results/app.json]

One slider step on the server is: the session's edit (``Session.set_parameter``: generate the
body with the local mapping and add the last fit's displacement), its vertex colours, and the
mesh encoded as GLB and queued for the browser (``_Page._show``, through viser). The baseline
is ``model.generate`` alone, compiled (:func:`springjax.app_session.generate`), measured in
the same run; the target is 30 updates a second. The browser's own drawing is not timed here
(it is the client's GPU, or software WebGL headless).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _timing import warm_time

import springjax as sj
from springjax import app as page
from springjax.app_session import Session, generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/app.json"))
    ap.add_argument("--reps", type=int, default=200)
    args = ap.parse_args()
    model = sj.load_default_model()
    f = np.asarray(model.mean_parameters, np.float32)
    t_generate = warm_time(lambda: generate(model, f, "local"), args.reps)

    server = page.App(model, "127.0.0.1", 8197)
    try:
        # A page's work without a browser attached: the same calls its slider callback makes.
        shown = page._Page.__new__(page._Page)
        shown.session, shown.faces, shown.colour_by = Session(model), np.asarray(model.template.faces), "none"
        shown.client = server.server  # the scene of every client (none here): the message is built and queued
        lo, hi = shown.session.ranges["calf_circumference"]
        values = np.linspace(lo, hi, args.reps)
        results = {}
        for colour in ("none", "last edit"):
            shown.colour_by = colour
            shown._show(shown.session.set_parameter("calf_circumference", float(values[0])))
            t0 = time.perf_counter()
            for v in values:
                shown._show(shown.session.set_parameter("calf_circumference", float(v)))
            results[colour] = (time.perf_counter() - t0) / args.reps
    finally:
        server.stop()
    print(f"model.generate alone, compiled (baseline): {1e3 * t_generate:.2f} ms")
    for colour, t in results.items():
        print(
            f"one slider step, colour {colour!r}: {1e3 * t:.2f} ms = {t / t_generate:.1f}x generate, "
            f"{1 / t:.0f} updates/s (target: 30/s)"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"generate_s": t_generate, "slider_step_s": results, "target_updates_per_s": 30}, indent=1)
    )


if __name__ == "__main__":
    main()
