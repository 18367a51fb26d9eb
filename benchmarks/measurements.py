"""The measurement set against independent references, on every plausible body, and its speed.

Run: python benchmarks/measurements.py [--n 100] [--outside 20] [--robust 1000] [--lines 20] [--speed 1000]
        [--out benchmarks/results/measurements.json]

1. **Agreement**, on ``n`` population bodies and ``outside`` bodies beyond the training range
   (the sampler's extremes: heaviest, thinnest, tallest, shortest): every girth, breadth and depth
   against the trimesh slice + SciPy ``ConvexHull`` reference (target ≤ 0.5 mm), every tape along
   the skin against the same reference for tapes (``springjax._reference.reference_tape``), and
   each tape link whose skin is convex (the whole mesh's section in the tape's plane joins its
   ends on the bulge side and is at most 1% longer than the tape: the tape bridges no hollow or
   gap; not the neck base, which a tape follows at a level, nor a wide tape) against libigl's
   exact geodesic between its ends, on the first 30 bodies of each set (target ≤ 1%).
2. **Defined everywhere**: undefined measurements on ``robust`` bodies of the default model 4 sd
   (Mahalanobis) from its population's mean, in random directions (target 0); and how many of
   them the posture check takes for posed (none should be), against the template in each example
   pose (each should be).
3. **Continuity** along ``lines`` straight lines between consecutive bodies (population bodies,
   then the heaviest and the thinnest): each measurement at :data:`LINE_STEPS` + 1 evenly spaced
   bodies on the line; a step over 0.5 mm that is over 4× both its neighbours' is looked at again
   in :data:`LINE_STEPS` finer steps, and is a jump if one of those is still over half of it (a
   steep stretch shrinks with the step; a jump does not). No target in the issue; a jump is where
   a fit's solve stalls.
4. **Speed** of the full set, float32, on this machine's cores: one body (after 40 warm-up
   calls); ``speed`` bodies batched; with gradients (one body: ∂Σm/∂v; batched: per-body
   gradients); against the reference (trimesh/SciPy/NumPy) measuring the same set one body at
   a time, in the same run.
"""

import argparse
import json
import time
import warnings
from pathlib import Path

import igl
import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from _builds import EXTREMES
from _timing import warm_time
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

import springjax as sj
from springjax import compile_cache, validate
from springjax import measure_plan as plan
from springjax._reference import reference_section, reference_tape
from springjax.measurements import MEASUREMENTS, Measurer, _plan, hull_arc
from springjax.population import sample_population
from springjax.pose import EXAMPLE_POSES, example_pose, lbs
from springjax.skeleton import skeleton_for
from springjax.template import PART_NAMES

SECTIONS = [n for n, m in MEASUREMENTS.items() if m.section_like]
TAPES = [n for n, m in MEASUREMENTS.items() if m.kind == "surface"]
GEODESIC_BODIES = 30  # exact geodesics are slow: the first 30 bodies of each set


def _reference_all(v, t):
    """Every section and tape of one body by the reference (and the NumPy heights/lengths/volume)."""
    out = {}
    for n in SECTIONS:
        per, breadth, depth = reference_section(v, n, t)
        out[n] = {"circumference": per, "breadth": breadth, "depth": depth}[MEASUREMENTS[n].kind]
    for n in TAPES:
        out[n] = reference_tape(v, n, t)[0]
    out["weight"] = 1000.0 * trimesh.Trimesh(v, t.faces, process=False).volume
    return out


def _skin_path(whole, a, b, nrm, e2):
    """Length of the section of the whole mesh by the plane (a, nrm) from a to b along the skin,
    on the bulge side (e₂ > 0): the shortest chain of slice segments joining them, or ∞ where
    the section does not join them there (a gap, or a detour round the other side)."""
    seg = trimesh.intersections.mesh_plane(whole, nrm, a)  # (S, 2, 3)
    seg = seg[((seg.mean(axis=1) - a) @ e2) > 0]
    if not len(seg):
        return np.inf
    pts = seg.reshape(-1, 3)
    to_ends = [np.linalg.norm(pts - x, axis=1) for x in (a, b)]
    if max(d.min() for d in to_ends) > 1e-6:
        return np.inf
    # A point where two faces meet is computed by both: merge within 1e-7 m.
    pairs = cKDTree(pts).query_pairs(1e-7, output_type="ndarray")
    same = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    n, node = connected_components(same, directed=False)
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    graph = coo_matrix((length, (node[0::2], node[1::2])), shape=(n, n)).tocsr()
    ends = [node[int(np.argmin(d))] for d in to_ends]
    return float(dijkstra(graph, directed=False, indices=ends[0])[ends[1]])


def _convex_links(v, t, c):
    """(name, link, tape, geodesic) for each tape link whose skin is convex on this body."""
    rows = []
    vj = jnp.asarray(v)
    whole = trimesh.Trimesh(v, t.faces, process=False)
    for n in TAPES:
        m = MEASUREMENTS[n]
        pos = {k: v[t.landmarks[k]] for k in m.landmarks}
        for link in plan.links(m):
            a, b = pos[link[0]], pos[link[1]]
            keys = plan.link_rows(m, link)
            fan = []  # one plane, or a taut link's fan of them: (arc, bulge) each
            for key, (_, _, bulge) in zip(
                keys, plan.link_ends(np, link, pos, lambda k: plan._ring_normal(np, v, c.ring_faces[k]), keys),
                strict=True,
            ):  # fmt: skip
                arc = hull_arc(
                    vj[c.link_verts[key]], c.link_edges[key], jnp.asarray(a), jnp.asarray(b), jnp.asarray(bulge),
                    plan.tape_offsets(m),
                )  # fmt: skip
                fan.append((float(arc), bulge))
            tape = float(plan.shortest(np, [f[0] for f in fan]))
            least, bulge = min(fan, key=lambda f: f[0])  # the convexity test: in the least arc's plane
            # The skin under the tape (the whole mesh's section in the least arc's plane, from
            # end to end): convex where the tape lies on it, i.e. it is no longer than the tape.
            chord = b - a
            nrm = np.cross(chord, bulge)
            nrm /= np.linalg.norm(nrm)
            e2 = np.cross(nrm, chord / np.linalg.norm(chord))
            skin = _skin_path(whole, a, b, nrm, e2)
            # A wide tape, and a tape that bridges a hollow or a gap (the skin under it longer
            # than it, or not joining its ends) are not geodesics. A closed tape's links are
            # (the neck base's, from landmark to landmark over the skin).
            if m.bridge or not skin <= 1.01 * least:
                continue
            geo = float(
                igl.exact_geodesic(
                    v,
                    t.faces.astype(np.int64),
                    VS=np.array([t.landmarks[link[0]]]),
                    VT=np.array([t.landmarks[link[1]]]),
                )[0]
            )
            rows.append((n, f"{link[0]}->{link[1]}", tape, geo))
    return rows


def agreement(bodies, t, measurer, label):
    got = {k: np.asarray(x, np.float64) for k, x in measurer(bodies.astype(np.float64)).items()}
    errs = {n: [] for n in (*SECTIONS, *TAPES)}
    geo = []
    c = _plan(t)
    for i, v in enumerate(bodies.astype(np.float64)):
        ref = _reference_all(v, t)
        for n in errs:
            errs[n].append(abs(got[n][i] - ref[n]) * 1000)
        if i < GEODESIC_BODIES:
            geo += [(n, link, 100 * (tape / g - 1)) for n, link, tape, g in _convex_links(v, t, c)]
    sec = max(max(errs[n]) for n in SECTIONS)
    tap = max(max(errs[n]) for n in TAPES)
    worst_geo = max((abs(r[2]) for r in geo), default=float("nan"))
    print(f"\n{label}: {len(bodies)} bodies")
    print(f"{'measurement':<34} {'max mm':>8} {'mean mm':>8}")
    for n in errs:
        print(f"{n:<34} {max(errs[n]):8.4f} {np.mean(errs[n]):8.4f}")
    print(f"worst section error {sec:.4f} mm [target <= 0.5 mm: {'met' if sec <= 0.5 else 'MISSED'}]")
    print(f"worst tape error vs the trimesh/ConvexHull tape {tap:.4f} mm")
    links = sorted({r[1] for r in geo})
    for link in links:
        rel = [r[2] for r in geo if r[1] == link]
        print(f"  convex link {link:<42} vs exact geodesic: {len(rel):3d} bodies, worst {max(rel, key=abs):+.2f}%")
    verdict = "no convex link" if not geo else ("met" if worst_geo <= 1 else "MISSED")
    print(f"worst convex link vs geodesic {worst_geo:.2f}% [target <= 1%: {verdict}]")
    return {
        "n": len(bodies),
        "max_mm": {n: float(max(e)) for n, e in errs.items()},
        "worst_section_mm": sec,
        "worst_tape_mm": tap,
        "convex_links": [{"measurement": a, "link": b, "rel_percent": float(c)} for a, b, c in geo],
        "worst_geodesic_percent": worst_geo,
    }


def robustness(n):
    model = sj.load_default_model()
    rng = np.random.default_rng(0)
    mean, cov = np.asarray(model.mean_parameters), np.asarray(model.cov_parameters)
    z = rng.normal(size=(n, len(mean)))
    z *= 4 / np.linalg.norm(z, axis=1, keepdims=True)
    f = mean + z @ np.linalg.cholesky(cov + 1e-12 * np.eye(len(mean))).T
    bodies = np.asarray(model.generate(f))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = Measurer(model.template)(bodies, on_undefined="ignore")
    undefined = int(sum(np.isnan(np.asarray(x)).sum() for x in m.values()))
    print(f"\nundefined measurements on {n} bodies 4 sd from the mean: {undefined} [target 0: "
          f"{'met' if undefined == 0 else 'MISSED'}]; named: {sorted(m.undefined)}")  # fmt: skip
    # The posture check (validate.posture_problem) on the same standing bodies, and on the
    # template in each example pose: which are taken for posed.
    flagged = sum(validate.posture_problem(b[None], model.template) is not None for b in bodies)
    skeleton = skeleton_for(model.template)
    poses = {
        name: validate.posture_problem(
            np.asarray(lbs(skeleton, model.template.vertices, example_pose(name, PART_NAMES)))[None], model.template
        )
        for name in EXAMPLE_POSES
    }
    print(f"taken for posed: {flagged} of these {n} standing bodies; of the template in the example poses: "
          + ", ".join(f"{k} {'no' if p is None else f'{p[1]} {p[2]:.0f} deg'}" for k, p in poses.items()))  # fmt: skip
    return {
        "bodies": n,
        "undefined": undefined,
        "names": sorted(m.undefined),
        "posed_standing": int(flagged),
        "posed_examples": {k: None if p is None else [p[1], p[2]] for k, p in poses.items()},
    }


LINE_STEPS = 120


def _jumps(measurer, a, b, names):
    """{name: (s, jump in mm or kg)} for each measurement that jumps on the line from a to b."""
    scale = {n: 1000.0 if MEASUREMENTS[n].unit == "m" else 1.0 for n in names}

    def along(s0, s1):
        s = np.linspace(s0, s1, LINE_STEPS + 1)
        got = measurer((1 - s)[:, None, None] * a + s[:, None, None] * b)
        return s, {n: np.diff(np.asarray(got[n], np.float64)) * scale[n] for n in names}

    s, steps = along(0.0, 1.0)
    out = {}
    for n, d in steps.items():
        size = np.abs(d)
        beside = np.maximum(np.r_[size[1:], 0.0], np.r_[0.0, size[:-1]])
        for k in np.flatnonzero((size > 0.5) & (size > 4 * beside)):
            _, fine = along(s[k], s[k + 1])
            if np.abs(fine[n]).max() > 0.5 * size[k]:
                out[n] = max(out.get(n, (0.0, 0.0)), (float(s[k]), float(d[k])), key=lambda x: abs(x[1]))
    return out


def continuity(t, n_lines):
    per = max(2, n_lines // 4)
    groups = [
        sample_population(n_lines - 2 * (per - 1) + 1, seed=5).vertices,
        sample_population(per, seed=7, settings=EXTREMES["heaviest"]).vertices,
        sample_population(per, seed=7, settings=EXTREMES["thinnest"]).vertices,
    ]
    measurer = Measurer(t)
    names = list(MEASUREMENTS)
    found: dict[str, list] = {}
    lines = 0
    for group in groups:
        group = group.astype(np.float64)
        for i in range(len(group) - 1):
            for n, (s, jump) in _jumps(measurer, group[i], group[i + 1], names).items():
                found.setdefault(n, []).append((lines, s, jump))
            lines += 1
    print(f"\ncontinuity: {lines} lines between bodies (population, then heaviest and thinnest), "
          f"{LINE_STEPS} steps each")  # fmt: skip
    for n, rows in sorted(found.items(), key=lambda kv: -len(kv[1])):
        worst = max(rows, key=lambda r: abs(r[2]))
        print(
            f"  {n:<34} jumps on {len(rows):2d} lines, largest {worst[2]:+8.2f} (line {worst[0]}, s = {worst[1]:.3f})"
        )
    print(f"measurements that jump: {len(found)} of {len(names)} [no target]")
    return {"lines": lines, "jumps": {n: [list(r) for r in rows] for n, rows in found.items()}}


def speed(t, n):
    pop = sample_population(min(n, 256), seed=1).vertices.astype(np.float32)
    bodies = np.concatenate([pop] * (-(-n // len(pop))))[:n]
    store = compile_cache.program_dir() if compile_cache.enabled() else None

    def stored():
        return {f: f.stat().st_mtime_ns for f in store.glob("*.jaxexport")} if store and store.is_dir() else {}

    before, events = stored(), []

    def listen(event, **_):
        events.append(event)

    jax.monitoring.register_event_listener(listen)
    t0 = time.perf_counter()
    measurer = Measurer(t)
    jax.block_until_ready(measurer(bodies[0]).values())  # set-up, then the program loaded or built
    first = time.perf_counter() - t0
    jax.monitoring.unregister_event_listener(listen)
    # The first call differs by 10x with what the caches held (the code changed since the last
    # run, or a cache is off): say what this one did.
    built = store is None or bool(stored().items() - before.items())  # a new or rewritten file
    compiled = "/jax/compilation_cache/cache_hits" not in events
    how = "traced and exported" if built else "loaded from the program store"
    how += ", compiled" if compiled else ", its compiled form from JAX's compilation cache"
    names = measurer.names
    one = measurer.one("both")
    d = jnp.float32(1000.0)
    # A new program's first few dozen one-body calls run up to twice as long as the later ones
    # (README): the row is the later ones, what a service that measures many bodies sees.
    single = warm_time(lambda: measurer(bodies[0]), 50, warmup=40)
    batched = warm_time(lambda: measurer(bodies), 2) / n
    grad_one = jax.jit(jax.grad(lambda v: jnp.sum(one(v, d))))
    single_grad = warm_time(lambda: grad_one(jnp.asarray(bodies[0])), 10)
    grad_many = jax.jit(lambda vs: jax.lax.map(grad_one, vs, batch_size=8))
    chunk = jnp.asarray(bodies[:64])
    batched_grad = warm_time(lambda: grad_many(chunk), 2) / 64
    t0 = time.perf_counter()
    for v in bodies[:5].astype(np.float64):
        _reference_all(v, t)
    ref = (time.perf_counter() - t0) / 5
    print(f"\nspeed, {len(names)} measurements, float32, {jax.device_count()} device(s):")
    print(
        f"  one body            {1000 * single:8.3f} ms  [target <= 1.5 ms: {'met' if single <= 1.5e-3 else 'MISSED'}]"
    )
    print(f"  batched ({n})      {1000 * batched:8.3f} ms per body [target <= 0.3 ms: "
          f"{'met' if batched <= 0.3e-3 else 'MISSED'}]")  # fmt: skip
    print(f"  first call of a new Measurer    {first:6.1f} s ({how})")
    print(f"  one body + gradient {1000 * single_grad:8.3f} ms")
    print(f"  batched + gradients {1000 * batched_grad:8.3f} ms per body (64 bodies, one core)")
    print(f"  reference (trimesh slices + SciPy ConvexHull + NumPy, {len(SECTIONS) + len(TAPES) + 1} of them) "
          f"{1000 * ref:8.1f} ms per body: springjax batched is {ref / batched:.0f}x faster, one body "
          f"{ref / single:.0f}x")  # fmt: skip
    return {
        "first_call_s": first,
        "first_call_program": "built" if built else "loaded",
        "first_call_compiled": compiled,
        "single_ms": 1000 * single,
        "batched_ms": 1000 * batched,
        "single_grad_ms": 1000 * single_grad,
        "batched_grad_ms": 1000 * batched_grad,
        "reference_ms": 1000 * ref,
        "n_measurements": len(names),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--outside", type=int, default=20)
    ap.add_argument("--robust", type=int, default=1000)
    ap.add_argument("--lines", type=int, default=20)
    ap.add_argument("--speed", type=int, default=1000)
    ap.add_argument("--out", default="benchmarks/results/measurements.json")
    args = ap.parse_args()
    t = sj.load_template()
    out = {}
    jax.config.update("jax_enable_x64", True)  # the agreement in float64; the speed in float32 arrays
    if True:
        measurer64 = Measurer(t, [*SECTIONS, *TAPES])
        out["population"] = agreement(sample_population(args.n, seed=123).vertices, t, measurer64, "population")
        per = -(-args.outside // len(EXTREMES))
        far = np.concatenate([sample_population(per, seed=7, settings=s).vertices for s in EXTREMES.values()])
        out["outside"] = agreement(far[: args.outside], t, measurer64, "outside the training range")
    out["robust"] = robustness(args.robust)
    out["continuity"] = continuity(t, args.lines)
    out["speed"] = speed(t, args.speed)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
