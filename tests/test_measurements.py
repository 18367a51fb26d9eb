"""Measurements: analytic shapes, agreement with the trimesh reference, gradients, transforms, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from springjax import compile_cache, mesh, validate
from springjax import measure_plan as plan
from springjax import measurements as M
from springjax import sections as S
from springjax._reference import reference_section
from springjax.measure_eval import evaluator
from springjax.population import WEIGHT_MAX, SamplerSettings, sample_population
from springjax.pose import N_POSE_ROWS, example_pose, lbs
from springjax.skeleton import skeleton_for
from springjax.template import PART_NAMES

TOL_ANALYTIC = 5e-4  # 0.5 mm, the bound for analytic shapes
TOL_REFERENCE = 1e-3  # 1 mm against the trimesh/ConvexHull reference

SECTIONS = [n for n, m in M.MEASUREMENTS.items() if m.section_like]


def _tube(profile, heights):
    """A closed-side tube mesh: rings of 2-D ``profile`` points (k, 2) in x-z at ``heights``."""
    k = len(profile)
    v = np.array([[x, y, z] for y in heights for x, z in profile])
    faces = []
    for r in range(len(heights) - 1):
        for i in range(k):
            a, b = r * k + i, r * k + (i + 1) % k
            c, d = a + k, b + k
            faces += [[a, b, d], [a, d, c]]
    return jnp.asarray(v), mesh.edges(np.array(faces))


def _cut(v, edges, y=0.37, max_crossings=1024):
    up, x = jnp.array([0.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0])
    origin = jnp.array([0.0, y, 0.0])
    return [float(a) for a in M.section_extents(v, edges, origin, up, x, max_crossings=max_crossings)]


def test_too_many_crossings_is_nan_not_a_wrong_girth():
    th = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    v, e = _tube(np.stack([0.1 * np.cos(th), 0.1 * np.sin(th)], 1), np.linspace(0, 1, 30))
    assert all(np.isnan(x) for x in _cut(v, e, max_crossings=256))  # 600 crossing edges (2 per quad)
    assert _cut(v, e, max_crossings=1024)[0] == pytest.approx(2 * np.pi * 0.1, abs=TOL_ANALYTIC)


def test_fewer_first_slots_fall_back_to_the_same_result():
    # A section with more crossings than the slots tried first is redone with all of them:
    # same perimeter, breadth, depth and gradient (200 crossings, 64 slots tried first).
    th = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    v, e = _tube(np.stack([0.1 * np.cos(th), 0.12 * np.sin(th)], 1), np.linspace(0, 1, 6))
    up, x, origin = jnp.array([0.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 0.37, 0.0])

    def girth(v, first):
        return M.section_extents(v, e, origin, up, x, max_crossings=256, expected_crossings=first)

    full, few = girth(v, None), girth(v, 64)
    assert [float(a) for a in few] == [float(a) for a in full]
    g_full, g_few = (jax.grad(lambda u, f=f: girth(u, f)[0])(v) for f in (None, 64))
    np.testing.assert_allclose(np.asarray(g_few), np.asarray(g_full), rtol=1e-12, atol=1e-15)  # summation order
    assert float(girth(v, 250)[0]) == float(full[0])  # enough slots: the first try is kept


def test_a_batch_takes_the_fast_slots_unless_one_of_its_bodies_needs_more():
    # Under vmap the choice of slots is one for the batch, not a select that runs both paths
    # for every body: the fast path's result where every body fits it, the wide path's for all
    # where one does not; either way each body's values are what it gives alone.
    th = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    v, e = _tube(np.stack([0.1 * np.cos(th), 0.12 * np.sin(th)], 1), np.linspace(0, 1, 6))
    up, x = jnp.array([0.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0])
    origins = jnp.array([[0.0, 0.37, 0.0], [0.0, 0.5, 0.0], [0.0, 2.0, 0.0]])  # the last one misses the tube

    def girth(o, first):
        return M.section_extents(v, e, o, up, x, max_crossings=256, expected_crossings=first)[0]

    alone = [float(girth(o, None)) for o in origins]
    assert alone[2] == 0.0 and alone[0] == pytest.approx(alone[1])
    # 200 crossings: 250 fast slots hold every body, 64 hold only the one that misses.
    for first in (250, 64):
        batched = jax.jit(jax.vmap(lambda o, f=first: girth(o, f)))(origins)
        np.testing.assert_allclose(np.asarray(batched), alone, rtol=1e-12)
    # A cond whose predicate is batched is turned into both branches and a select: the cond is
    # still there only where the predicate is one for the batch.
    assert "cond[" in str(jax.make_jaxpr(jax.vmap(lambda o: girth(o, 64)))(origins))


def test_first_crossings_are_the_crossing_edges_in_order():
    # The compaction of the crossing flags (32-bit words, their prefix count and a bit search
    # within a word) keeps the first `slots` crossing edges in order, for any count: none, a
    # few, exactly as many as slots, more; across word boundaries (candidate counts not a
    # multiple of 32, and exactly one), full words, and more slots than candidates.
    rng = np.random.default_rng(3)
    cases = ((1000, 64, 0.0), (1000, 64, 0.03), (97, 16, 0.5), (2021, 192, 0.2), (48, 48, 1.0))
    cases += ((64, 40, 0.9), (32, 32, 1.0), (33, 1, 1.0), (5, 12, 0.6), (6934, 272, 0.04))
    for n, slots, p in cases:
        crosses = rng.random(n) < p
        got = np.asarray(S._first_crossings(jnp.asarray(crosses), slots))
        want = np.flatnonzero(crosses)[:slots]
        assert got.shape == (slots,) and got.dtype == np.int32
        np.testing.assert_array_equal(got[: len(want)], want)
        assert (got[len(want) :] == n - 1).all()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_hull_walk_picks_the_largest_slot_of_largest_projection(dtype):
    # The one-pass integer key (projection rounded, slot in the low bits) must pick what the
    # two passes pick: the largest projection, then the largest slot attaining it. Random
    # points (no ties), repeated points (exact ties: the larger slot wins), slots that hold no
    # crossing, a wide row of 1,024 slots, and a row with no crossing at all (slot 0).
    rng = np.random.default_rng(5)
    u = np.asarray(S._directions(S.N_DIRECTIONS, dtype))
    for n, p in ((7, 1.0), (112, 0.6), (1024, 0.3), (64, 0.0)):
        q = (rng.normal(size=(n, 2)) * 0.2).astype(dtype)
        q[n // 2 :: 3] = q[n // 2]  # repeated points
        crosses = rng.random(n) < p
        proj = np.where(crosses, u @ q.T, -np.inf)
        want = np.zeros(len(u), int)
        for k in range(len(u)):
            best = np.flatnonzero(proj[k] == proj[k].max()) if crosses.any() else [0]
            want[k] = best[-1]
        got = np.asarray(S._hull_chain(jnp.asarray(q), jnp.asarray(crosses), jnp.asarray(u)))
        np.testing.assert_array_equal(got, q[want], err_msg=f"{n} slots, {dtype.__name__}")


def test_cylinder():
    r, k = 0.15, 200  # 200 segments: the polygon is 0.04 mm shorter than the circle
    th = np.linspace(0, 2 * np.pi, k, endpoint=False)
    v, e = _tube(np.stack([r * np.cos(th), r * np.sin(th)], 1), np.linspace(0, 1, 30))
    per, breadth, depth = _cut(v, e)
    assert per == pytest.approx(2 * np.pi * r, abs=TOL_ANALYTIC)
    assert breadth == pytest.approx(2 * r, abs=TOL_ANALYTIC) and depth == pytest.approx(2 * r, abs=TOL_ANALYTIC)


def test_elliptic_cylinder():
    a, b, k = 0.16, 0.10, 240
    th = np.linspace(0, 2 * np.pi, k, endpoint=False)
    v, e = _tube(np.stack([a * np.cos(th), b * np.sin(th)], 1), np.linspace(0, 1, 30))
    h = ((a - b) / (a + b)) ** 2
    ramanujan = np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
    per, breadth, depth = _cut(v, e)
    assert per == pytest.approx(ramanujan, abs=TOL_ANALYTIC)
    assert breadth == pytest.approx(2 * a, abs=TOL_ANALYTIC) and depth == pytest.approx(2 * b, abs=TOL_ANALYTIC)


def test_box():
    w, d, n = 0.30, 0.20, 20
    side = np.linspace(0, 1, n, endpoint=False)
    ring = np.concatenate([
        np.stack([-w / 2 + w * side, np.full(n, -d / 2)], 1),
        np.stack([np.full(n, w / 2), -d / 2 + d * side], 1),
        np.stack([w / 2 - w * side, np.full(n, d / 2)], 1),
        np.stack([np.full(n, -w / 2), d / 2 - d * side], 1),
    ])  # fmt: skip
    v, e = _tube(ring, np.linspace(0, 1, 10))
    per, breadth, depth = _cut(v, e)
    assert per == pytest.approx(2 * (w + d), abs=TOL_ANALYTIC)
    assert breadth == pytest.approx(w, abs=TOL_ANALYTIC) and depth == pytest.approx(d, abs=TOL_ANALYTIC)


def test_concave_section_reads_like_a_tape():
    # A star-shaped (concave) section: the tape spans the hull, not the star's long outline.
    k = 400
    th = np.linspace(0, 2 * np.pi, k, endpoint=False)
    rad = 0.15 + 0.03 * np.cos(5 * th)
    v, e = _tube(np.stack([rad * np.cos(th), rad * np.sin(th)], 1), np.linspace(0, 1, 8))
    per = _cut(v, e, y=0.5)[0]
    outline = np.sum(
        np.linalg.norm(np.diff(np.stack([rad * np.cos(th), rad * np.sin(th)], 1), axis=0, append=[[0.18, 0]]), axis=1)
    )
    assert per < outline - 0.05

    assert per == pytest.approx(ConvexHull(np.stack([rad * np.cos(th), rad * np.sin(th)], 1)).area, abs=TOL_ANALYTIC)


@pytest.fixture(scope="module")
def bodies():
    return sample_population(8, seed=11).vertices


@pytest.fixture(scope="module")
def measured(bodies):
    return M.measure(bodies, SECTIONS)


def test_sections_agree_with_reference(template, bodies, measured):
    for i in range(len(bodies)):
        for name in SECTIONS:
            per, breadth, depth = reference_section(bodies[i], name, template)
            kind = M.MEASUREMENTS[name].kind
            ref = {"circumference": per, "breadth": breadth, "depth": depth}[kind]
            assert float(measured[name][i]) == pytest.approx(ref, abs=TOL_REFERENCE), name


def test_template_values_are_sensible(template):
    m = {k: float(v) for k, v in M.measure(template.vertices).items()}
    assert m["stature"] == pytest.approx(template.stature, abs=1e-6)
    assert 45 < m["weight"] < 70
    assert 0.5 < m["head_circumference"] < 0.62
    assert m["chest_circumference"] > m["natural_waist_circumference"]
    assert m["hip_circumference"] >= m["gluteal_hip_circumference"] - 1e-9
    assert m["calf_circumference"] > m["ankle_circumference"]
    assert 0.4 < m["crotch_height"] / m["stature"] < 0.5
    # A tape along the skin is never shorter than the straight line or the height it spans.
    assert m["inside_leg_length"] > m["crotch_height"] and m["outside_leg_length"] > m["iliac_crest_height"]
    assert m["arm_length"] >= m["upper_arm_length"] + m["forearm_length"] - 1e-9
    assert m["across_back_width"] > 0.25 and m["neck_base_circumference"] > m["neck_circumference"]
    assert all(v > 0 for v in m.values())


def test_weight_is_volume_times_density(template):
    vol = trimesh.Trimesh(template.vertices, template.faces).volume
    assert float(M.measure(template.vertices, "weight")["weight"]) == pytest.approx(1000 * vol, rel=1e-9)
    assert float(M.measure(template.vertices, "weight", density=1050)["weight"]) == pytest.approx(1050 * vol, rel=1e-9)


def test_scaling_is_linear(template):
    m1 = M.measure(template.vertices, ["stature", "chest_circumference", "forearm_length", "weight"])
    m2 = M.measure(template.vertices * 1.1, ["stature", "chest_circumference", "forearm_length", "weight"])
    for k in ("stature", "forearm_length"):
        assert float(m2[k]) == pytest.approx(1.1 * float(m1[k]), rel=1e-6)
    # The horizontal plane sits PLANE_OFFSET (not 1.1 x PLANE_OFFSET) above its landmark.
    assert float(m2["chest_circumference"]) == pytest.approx(1.1 * float(m1["chest_circumference"]), rel=1e-3)
    assert float(m2["weight"]) == pytest.approx(1.331 * float(m1["weight"]), rel=1e-6)


def test_batched_jit_and_shapes(bodies, measured):
    names = ["chest_circumference", "stature"]
    batched = M.measure(bodies[:2], names)
    for i in range(2):
        single = M.measure(bodies[i], names)
        for n in names:
            np.testing.assert_allclose(batched[n][i], single[n], rtol=1e-6)
    jitted = jax.jit(lambda v: M.measure(v, names)["chest_circumference"])(jnp.asarray(bodies[:2]))
    np.testing.assert_allclose(jitted, batched["chest_circumference"], rtol=1e-6)
    assert M.measure(bodies.reshape(2, 4, -1, 3), "stature")["stature"].shape == (2, 4)


def test_a_measurer_first_called_under_a_trace_keeps_nothing_of_it(template):
    # A Measurer first called inside a caller's jit once kept that trace's tracer for the
    # density (a number there becomes one): a jit(f) traced after jit(grad(f)) closed over it,
    # and its second call failed ("Execution supplied 1 arguments but compiled program
    # expected 2"). Called with a number as users call it, under jit, grad and again.
    measurer = M.Measurer(template, ["weight", "stature"])
    v = jnp.asarray(template.vertices, dtype=jnp.float64)

    def f(x):
        m = measurer(x)
        return m["weight"] + m["stature"]

    g = jax.jit(jax.grad(f))(v)
    first, second = jax.jit(f)(v), jax.jit(f)(v)
    assert float(first) == float(second) == pytest.approx(sum(measurer(template.vertices).values()), rel=1e-12)
    assert bool(jnp.isfinite(g).all()) and float(jnp.abs(g).sum()) > 0
    assert not isinstance(getattr(measurer, "_last_density", (None, None))[1], jax.core.Tracer)


def test_the_one_body_evaluator_is_compiled_and_checks_its_mode(bodies, measured):
    """``Measurer.one`` called on concrete arrays runs one compiled program, and gives what a
    call of the Measurer gives; under a caller's trace it is part of the caller's program."""
    measurer = M.Measurer(M.load_template(), SECTIONS)
    one = measurer.one("fast")
    d, v = jnp.asarray(1000.0, dtype=jnp.float64), jnp.asarray(bodies[0])
    compiles = []

    def listen(event, seconds, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(seconds)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        got = one(v, d)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert len(compiles) == 1  # one program, not one per operation
    np.testing.assert_allclose(got, [measured[n][0] for n in SECTIONS], rtol=1e-6)  # float32 bodies
    jaxpr = jax.make_jaxpr(lambda x: one(x, d))(v)
    assert jaxpr.eqns and not [e for e in jaxpr.eqns if e.params.get("name") == "one"]  # inlined
    with pytest.raises(M.InputError, match="mode must be one of"):
        measurer.one("slow")


def test_gradients_finite_and_match_differences(bodies):
    names = list(M.MEASUREMENTS)
    v = jnp.asarray(bodies[0], dtype=jnp.float64)
    direction = jnp.asarray(np.random.default_rng(0).normal(size=v.shape))

    def every(x):
        m = M.measure(x, names)
        return jnp.stack([m[n] for n in names])

    # One compiled program, not the op-by-op trace of every measurement: forward mode gives
    # each measurement's directional derivative ∂m/∂v·d, reverse mode (the transpose of the
    # same linearisation, as jax.grad takes it) the gradient ∇Σm.
    @jax.jit
    def derivatives(x, d):
        _, linear = jax.linearize(every, x)
        (g,) = jax.linear_transpose(linear, x)(jnp.ones(len(names), x.dtype))
        return linear(d), g

    tangents, g = derivatives(v, direction)
    assert bool(jnp.isfinite(g).all()) and bool(jnp.isfinite(tangents).all())
    # A girth, an extremum girth, a breadth, tapes along the skin: their derivatives are a custom
    # JVP through the hull walk's chain. (Not a tape of parallel planes either side of the
    # midline, such as back_waist_length: on a mirror-symmetric body the two planes' sections
    # coincide, so the hull's points tie between them, a kink where a central difference
    # averages the two sides' derivatives.) The differences are of measure's own program.
    some = (
        "chest_circumference",
        "hip_circumference",
        "hip_thickness",
        "across_back_width",
        "neck_base_circumference",
        "forearm_length",
        "weight",
        "stature",
    )
    eps = 1e-7
    plus, minus = (M.measure(v + s * eps * direction, some, on_undefined="raise") for s in (1, -1))
    for name in some:
        fd = (float(plus[name]) - float(minus[name])) / (2 * eps)
        assert float(tangents[names.index(name)]) == pytest.approx(fd, rel=1e-4, abs=1e-6), name
    # Reverse mode transposes the same JVP: ⟨∇Σm, d⟩ equals Σ_m ∂m/∂v·d.
    assert float(jnp.vdot(g, direction)) == pytest.approx(float(tangents.sum()), rel=1e-9)


def test_an_overflowed_section_leaves_the_other_gradients_finite(template):
    # The fast evaluator on a crumpled body (2 cm of noise) whose chest plane and tape planes cross
    # more edges than their fast slots: those measurements are NaN. The others' gradients are the
    # wide evaluator's, not NaN: an overflowed arc inside a taut fan's blend once made the reverse
    # pass NaN at 27 coordinates for every measurement (a zero cotangent times NaN partials).
    names = ["cervicale_to_wrist_length", "chest_circumference", "hip_circumference", "stature"]
    measurer = M.Measurer(template, names)
    fast, wide = measurer.one("fast"), measurer.one("wide")
    t = np.asarray(template.vertices, np.float64)
    crumpled = jnp.asarray(t + np.random.default_rng(0).normal(size=t.shape) * 0.02)
    got, want = np.asarray(fast(crumpled, 1000.0)), np.asarray(wide(crumpled, 1000.0))
    assert np.isnan(got[:2]).all() and not np.isnan(want).any()
    np.testing.assert_array_equal(got[2:], want[2:])
    jac_fast = np.asarray(jax.jit(jax.jacrev(fast))(crumpled, 1000.0))
    jac_wide = np.asarray(jax.jit(jax.jacrev(wide))(crumpled, 1000.0))
    np.testing.assert_allclose(jac_fast[2:], jac_wide[2:], rtol=1e-12, atol=1e-15)  # two programs' rounding
    assert np.abs(jac_fast[2]).sum() > 0
    assert np.isfinite(jac_fast[:2]).all()  # the undefined ones' too (their NaN parts add 0)


def test_the_landmarks_are_read_from_the_body_in_one_gather(template):
    # Under reverse mode each read of the body becomes a scatter-add into zeros the size of the
    # body: the heights and lengths read each landmark where they used it, one slice each, and
    # their gradient cost several times what it does with one read. They take one gather, and
    # the floor one column of the body.
    names = [n for n, m in M.MEASUREMENTS.items() if m.kind in ("height", "length")]
    one = evaluator(names, M._plan(template))
    jaxpr = jax.make_jaxpr(one)(jnp.asarray(template.vertices, jnp.float32), 1000.0).jaxpr
    body = jaxpr.invars[0]
    reads = sorted(e.primitive.name for e in jaxpr.eqns if any(x is body for x in e.invars))
    assert reads == ["gather", "slice", "stop_gradient"], reads
    # The value and its gradient are what the landmarks one by one gave: a height's gradient is
    # +1 at its landmark's y and −1 shared by the lowest vertices' (the soles' mirrored pairs tie).
    v = jnp.asarray(template.vertices, jnp.float64)
    i = names.index("stature")
    g = np.asarray(jax.grad(lambda x: one(x, 1000.0)[i])(v))
    top = template.landmarks[M.MEASUREMENTS["stature"].landmarks[0]]
    lowest = np.flatnonzero(template.vertices[:, 1] == template.vertices[:, 1].min())
    assert g[top, 1] == 1.0 and not g[:, [0, 2]].any()
    assert set(np.flatnonzero(g[:, 1] < 0)) <= set(lowest) and g[:, 1].sum() == pytest.approx(0.0, abs=1e-12)


def test_names_and_aliases():
    assert len(M.SEMANTIC_PARAMETERS) == 23
    assert M.SEMANTIC_PARAMETERS[0] == "forearm_length" and M.SEMANTIC_PARAMETERS[-1] == "upper_body_height"
    assert M.resolve_names(["waist", "Chest", "check circumference"]) == (
        "natural_waist_circumference",
        "chest_circumference",
        "neck_circumference",
    )
    with pytest.raises(
        ValueError, match=r"unknown measurement 'wasit_circumference'\. Did you mean waist_circumference"
    ):
        M.resolve_names("wasit_circumference")


def test_bad_inputs(template):
    v = template.vertices
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 13380, 3\)"):
        M.measure(v[:100])
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        M.measure(bad)
    with pytest.raises(ValueError, match="millimetres"):
        M.measure(v * 1000)
    with pytest.raises(ValueError, match="centimetres"):
        M.measure(v * 100)
    with pytest.raises(ValueError, match="wrong unit"):
        M.measure(v * 0.1)
    with pytest.raises(ValueError, match="density must be a finite number"):
        M.measure(v, "weight", density=1.0)
    # Once its program is built, a call checks the body while the program runs: the same errors.
    measurer = M.Measurer(template, ["stature"])
    want = measurer(v)["stature"]
    for body, message in [(bad, "NaN"), (v * 1000, "millimetres"), (v[:, [0, 2, 1]], "stands along"),
                          (v * [-1, 1, 1], "mirrored")]:  # fmt: skip
        assert len(measurer.program.compiled) == 1  # one body's program, built by the first call
        with pytest.raises(ValueError, match=message):
            measurer(body)
    assert measurer(v)["stature"] == want


def _faces_of(v_rings, k):
    faces = []
    for r in range(v_rings - 1):
        for i in range(k):
            a, b = r * k + i, r * k + (i + 1) % k
            faces += [[a, b, b + k], [a, b + k, a + k]]
    return np.array(faces)


def _tube_with_sliver(gap_faces=0):
    """A round tube (r = 0.1, 64 sides) and, beside it in the same mesh, a short flat strip.

    With ``gap_faces`` > 0 that many quads of the tube are left out, so its section is open.
    """
    k, heights = 64, np.linspace(0.0, 1.0, 6)
    th = np.linspace(0, 2 * np.pi, k, endpoint=False)
    tube = np.array([[0.1 * np.cos(t), y, 0.1 * np.sin(t)] for y in heights for t in th])
    faces = _faces_of(len(heights), k)
    if gap_faces:
        quad = np.arange(len(faces)) // 2 % k
        faces = faces[quad >= gap_faces]
    # The strip: 3 x 2 grid of quads in the plane x = 0.16, spanning z in [0, 0.03].
    strip = np.array([[0.16, y, z] for y in heights[1:4] for z in (0.0, 0.015, 0.03)]) + 0
    s = len(tube) + np.arange(9).reshape(3, 3)
    sf = [[s[i, j], s[i, j + 1], s[i + 1, j + 1]] for i in range(2) for j in range(2)]
    sf += [[s[i, j], s[i + 1, j + 1], s[i + 1, j]] for i in range(2) for j in range(2)]
    faces = np.concatenate([faces, np.array(sf)])
    v = np.concatenate([tube, strip])
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return jnp.asarray(v), np.unique(e, axis=0), faces


def _cut_pieces(v, e, faces, largest):
    up, x, origin = jnp.array([0.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 0.37, 0.0])
    nb = M.edge_neighbours(e, faces) if largest else None
    # 180 directions: the 64-gon's vertices turn by exactly the step of 64 and some would be stepped over.
    return M.section_extents(
        v, e, origin, up, x, n_directions=180, max_crossings=256, expected_crossings=64, neighbours=nb
    )


def test_longest_closed_piece_leaves_out_a_sliver_beside_it():
    v, e, f = _tube_with_sliver()
    ring = 2 * np.pi * 0.1 * np.sinc(1 / 64)  # the 64-gon's perimeter
    per, breadth, _ = (float(a) for a in _cut_pieces(v, e, f, largest=True))
    assert per == pytest.approx(ring, abs=1e-9)
    assert breadth == pytest.approx(0.2, abs=1e-9)
    per_all, breadth_all, _ = (float(a) for a in _cut_pieces(v, e, f, largest=False))
    assert per_all > ring + 0.05 and breadth_all == pytest.approx(0.26, abs=1e-9)
    # The sliver carries no gradient; the ring's points do, as without the sliver.
    g = jax.grad(lambda u: _cut_pieces(u, e, f, largest=True)[0])(v)
    assert float(jnp.abs(g[len(v) - 9 :]).max()) == 0.0
    ring_only = jax.grad(lambda u: _cut_pieces(u, e[e.max(1) < len(v) - 9], f[f.max(1) < len(v) - 9], True)[0])(v)
    np.testing.assert_allclose(np.asarray(g), np.asarray(ring_only), atol=1e-12)


def test_edge_neighbours_checks_its_input():
    with pytest.raises(ValueError, match=r"edges \(E, 2\) and faces \(F, 3\)"):
        M.edge_neighbours(np.array([[0, 1, 2]]), np.array([[0, 1, 2]]))


def test_an_open_longest_piece_keeps_every_piece():
    # A part boundary that cuts the ring open makes its pieces uncertain: all of them count.
    v, e, f = _tube_with_sliver(gap_faces=3)
    assert [float(a) for a in _cut_pieces(v, e, f, True)] == [float(a) for a in _cut_pieces(v, e, f, False)]


def _whole_part(v, template, name):
    """The hull perimeter of the plane section of every face of the measurement's parts (all pieces)."""
    m = M.MEASUREMENTS[name]
    faces = template.faces[np.isin(template.face_parts, [template.part_index(p) for p in m.parts])]
    ((origin, normal, ref),) = plan.planes([v[template.landmarks[n]] for n in m.landmarks], m, np)
    normal = normal / np.linalg.norm(normal)
    cut = trimesh.intersections.mesh_plane(trimesh.Trimesh(v, faces, process=False), normal, origin)
    pts = cut.reshape(-1, 3) - origin
    e1 = ref - (ref @ normal) * normal  # the plane's reference direction, in the plane
    e1 = e1 / np.linalg.norm(e1)
    return ConvexHull(np.stack([pts @ e1, pts @ np.cross(normal, e1)], axis=1)).area


@pytest.mark.parametrize(("index", "name"), [(3009, "upper_arm_circumference"), (3122, "underbust_circumference")])
def test_pieces_off_the_tape_are_left_out_on_population_bodies(template, index, name):
    # Found over 200 population bodies: an armpit sliver beside the upper-arm ring, and hanging
    # breasts cut as loops of their own below the underbust ring. The upper arm's sliver, the
    # torso's side, is no longer among its faces (Measurement.facing_out); the breasts' loops are
    # left out by the piece rule.
    v = np.asarray(sample_population(1, seed=0, start=index).vertices[0], np.float64)
    got = float(M.measure(v, name)[name])
    assert got == pytest.approx(reference_section(v, name, template)[0], abs=TOL_REFERENCE)
    assert got < _whole_part(v, template, name) - 0.01
    m = M.MEASUREMENTS[name]
    if m.facing_out:
        return
    c = M._plan(template)
    lm = [jnp.asarray(v[c.landmark_index[n]]) for n in m.landmarks]
    key = plan.section_key(m)
    sub = jnp.asarray(v[c.section_verts[key]])
    every = float(M.section_extents(sub, c.section_edges[key], *plan.planes(lm, m, jnp)[0])[0])
    assert got < every - 0.01


def test_neck_is_cut_across_the_neck_not_through_the_shoulders(template):
    # Population body 3072: a horizontal plane half-way up the front of its neck ran 2 cm below
    # the cervicale, through the trapezius, and read 54.6 cm. The neck plane goes through the
    # front and back mid-neck points and contains the left-right axis.
    v = np.asarray(sample_population(1, seed=0, start=3072).vertices[0], np.float64)
    got = float(M.measure(v, "neck")["neck_circumference"])
    assert 0.30 < got < 0.45
    assert got == pytest.approx(reference_section(v, "neck_circumference", template)[0], abs=TOL_REFERENCE)
    lm = {n: v[template.landmarks[n]] for n in ("suprasternale", "chin", "cervicale", "nuchale")}
    ((origin, normal, ref),) = plan.planes(list(lm.values()), M.MEASUREMENTS["neck_circumference"], np)
    back = 0.5 * (lm["cervicale"] + lm["nuchale"])
    assert np.dot(back - origin, normal) == pytest.approx(0.0, abs=1e-12)
    assert np.dot(ref, normal) == 0.0 and np.allclose(origin, 0.5 * (lm["suprasternale"] + lm["chin"]))
    # A front-back plane needs its four landmarks.
    with pytest.raises(ValueError, match="four landmarks"):
        M.Measurement(
            "bad", "circumference", "m", ("neck",), "", landmarks=("chin", "nuchale"), plane=("front_back", 0.5)
        )


def test_any_batch_size_reuses_a_few_programs(bodies, monkeypatch):
    """One body has its program; more go through in chunks, the last padded: 3, 4, 8 and 10
    bodies with a chunk of 4 all run the 4-body program, and the padding changes nothing."""
    monkeypatch.setattr(M, "MEASURE_CHUNK", 4)
    names = ["wrist_circumference", "stature", "chest_circumference"]
    measurer = M.Measurer(M.load_template(), names)
    one_by_one = np.stack([np.stack([np.asarray(measurer(b)[n]) for n in names]) for b in bodies])
    fn = measurer.program
    before = len(fn.compiled)
    for n in (3, 4, 8):
        got = measurer(bodies[:n])
        np.testing.assert_allclose(np.stack([got[k] for k in names], 1), one_by_one[:n], rtol=1e-6)
    assert len(fn.compiled) - before == 1  # the 4-body program (1 body was compiled above)
    many = measurer(np.concatenate([bodies, bodies[:2]]))  # 10 = 4 + 4 + 2 (padded to 4)
    np.testing.assert_allclose(many["stature"], np.concatenate([one_by_one[:, 1], one_by_one[:2, 1]]), rtol=1e-6)
    assert len(fn.compiled) - before == 1
    # The one-shot form gives the same values.
    np.testing.assert_allclose(M.measure(bodies[:3], names)["stature"], one_by_one[:3, 1], rtol=1e-6)


def test_a_body_measures_the_same_in_any_batch(bodies):
    """Every chunk of a batch runs one program, so a body's float32 measurements are the same to
    the bit whatever batch it comes in and wherever it is there (training streamed a chunk at a
    time must equal training in memory)."""
    measurer = M.Measurer(M.load_template())
    b = np.asarray(bodies, np.float32)
    whole = measurer(np.concatenate([b, b, b[:3]]))  # chunks of 8, 8, 8 and 3 padded to 8
    pair, reverse = measurer(b[1:3]), measurer(b[::-1])  # padded to 8; a chunk of its own
    for n in measurer.names:
        w = np.asarray(whole[n])
        np.testing.assert_array_equal(pair[n], w[1:3], err_msg=n)
        np.testing.assert_array_equal(pair[n], w[-2:], err_msg=n)
        np.testing.assert_array_equal(reverse[n], w[8:16][::-1], err_msg=n)


def test_a_new_measurer_loads_its_program_from_the_store(bodies, tmp_path, monkeypatch):
    """A Measurer of names measured before (in this process or an earlier one) loads the
    stored program: it never builds its evaluator, and measures the same values."""
    monkeypatch.setenv("SPRINGJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(compile_cache.ENV_SWITCH, "1")
    names = ["stature", "hip_circumference"]
    first = M.Measurer(M.load_template(), names)(bodies[:2])
    assert list(compile_cache.program_dir().glob("measure-*.jaxexport"))
    second = M.Measurer(M.load_template(), names)
    again = second(bodies[:2])
    assert not second._ones  # loaded from the store, not traced
    for n in names:
        np.testing.assert_array_equal(np.asarray(again[n]), np.asarray(first[n]))


def test_the_upper_arm_girth_is_read_round_the_arm_not_the_side_under_the_armpit(template):
    # Between population bodies 9 and 10 of seed 5 the arm meets the side: at 70.15% of the way
    # the mid-arm plane crosses the armpit faces that join the arm's ring to the torso's side
    # (which the part upper_arm_l holds), and the part's whole section reads about 399 mm where
    # the arm's own ring is 354 mm. Only the faces facing away from the arm's axis count, so a
    # step of 0.05% moves the girth by a fraction of a millimetre, not 45 mm.
    m = M.MEASUREMENTS["upper_arm_circumference"]
    arm = template.face_parts == template.part_index("upper_arm_l")
    g = np.asarray(sample_population(11, seed=5).vertices[9:11], np.float64)

    near, far = ((1 - s) * g[0] + s * g[1] for s in (0.701, 0.7015))
    got = M.measure(np.stack([near, far]), "upper_arm_circumference")["upper_arm_circumference"]
    assert abs(float(got[1] - got[0])) < 1e-3
    assert float(got[1]) == pytest.approx(reference_section(far, m.name, template)[0], abs=TOL_REFERENCE)
    assert _whole_part(far, template, m.name) > float(got[1]) + 0.03
    # The selection drops the side's faces, none of the template's own ring: there the girth is
    # the part's whole section.
    kept = plan.section_faces(m, template)
    assert kept.sum() < arm.sum() and not (kept & ~arm).any()
    t = np.asarray(template.vertices, np.float64)
    assert float(M.measure(t, m.name)[m.name]) == pytest.approx(_whole_part(t, template, m.name), abs=TOL_REFERENCE)
    with pytest.raises(ValueError, match="facing_out"):
        M.Measurement("bad", "circumference", "m", ("thigh_l",), "", landmarks=("crotch",),
                      plane=("horizontal", 0.0), facing_out=True)  # fmt: skip


def test_the_neck_girth_is_read_round_the_neck_not_over_the_shoulders(template):
    # Population body 3031: its shoulders rise to the mid-neck plane, and the neck part's faces
    # over them (more than 7 cm from the neck's axis on the template) read 565 mm, more than
    # its neck base girth (484 mm). Only the faces within the reach count.
    m = M.MEASUREMENTS["neck_circumference"]
    neck = template.face_parts == template.part_index("neck")

    v = np.asarray(sample_population(1, seed=0, start=3031).vertices[0], np.float64)
    got = float(M.measure(v, "neck")["neck_circumference"])
    assert got == pytest.approx(reference_section(v, "neck_circumference", template)[0], abs=TOL_REFERENCE)
    assert got < _whole_part(v, template, "neck_circumference") - 0.015
    # The reach leaves the neck itself whole: it drops faces, but none the template's plane cuts.
    assert plan.section_faces(m, template).sum() < neck.sum()
    t = np.asarray(template.vertices, np.float64)
    on_template = float(M.measure(t, "neck")["neck_circumference"])
    assert on_template == pytest.approx(reference_section(t, "neck_circumference", template)[0], abs=TOL_REFERENCE)
    assert on_template == pytest.approx(_whole_part(t, template, "neck_circumference"), abs=TOL_REFERENCE)
    with pytest.raises(ValueError, match="reach"):
        M.Measurement(
            "bad", "circumference", "m", ("neck",), "", landmarks=("chin",), plane=("horizontal", 0.0), reach=0.07
        )


def test_the_neck_girth_of_the_heaviest_bodies_is_the_whole_section(template):
    """On the population's heaviest bodies the mid-neck plane crosses neck edges far from the
    template's plane; every one of them within the reach is a candidate, so the girth is the
    reference's."""
    heavy = sample_population(1, seed=7, settings=SamplerSettings(weight=(WEIGHT_MAX, 0.01))).vertices[0]
    got = float(M.Measurer(template, ["neck_circumference"])(heavy)["neck_circumference"])
    assert got == pytest.approx(reference_section(heavy, "neck_circumference", template)[0], abs=5e-4)


def test_a_posed_body_is_warned_about_and_a_standing_one_of_any_build_is_not(template):
    """The measurements are defined standing: measuring a seated body gave a stature 387 mm
    short and a thigh girth 298 mm long, silently. A body whose limb stands over POSE_LIMIT from
    the template's pose is measured with a PostureWarning naming the body, the limb and the
    angle; standing bodies of every build are not (the suite turns a warning into a failure)."""
    skeleton = skeleton_for(template)
    for name in ("t_pose", "arms_down", "walk", "sit", "wave"):
        posed = np.asarray(lbs(skeleton, template.vertices, example_pose(name, PART_NAMES)))
        with pytest.warns(M.PostureWarning, match=r"the body is posed: its (left|right) [a-z ]+ is turned \d+°"):
            m = M.measure(posed, "stature")
        assert np.isfinite(m["stature"])  # measured all the same
    sit = np.asarray(lbs(skeleton, template.vertices, example_pose("sit", PART_NAMES)))
    with pytest.warns(M.PostureWarning, match=r"body 1 of 2 is posed: its (left|right) thigh is turned 8[34]°"):
        M.measure(np.stack([template.vertices, sit]), "stature")
    # A thigh turned 15° is within what shape alone does to its landmarks (11.7° at most over
    # the sampler's extremes and the model's 4 sd bodies); 25° is posed.
    for degrees, posed in ((15, False), (25, True)):
        pose = np.zeros((N_POSE_ROWS, 3))
        pose[PART_NAMES.index("thigh_l")] = [np.radians(degrees), 0.0, 0.0]
        v = np.asarray(lbs(skeleton, template.vertices, pose))
        assert (validate.posture_problem(v[None], template) is not None) == posed, degrees
    standing = [sample_population(6, seed=2).vertices]
    standing += [
        sample_population(3, seed=7, settings=SamplerSettings(weight=w)).vertices
        for w in ((WEIGHT_MAX, 0.01), (0.0, 0.01))
    ]
    assert validate.posture_problem(np.concatenate(standing), template) is None
    M.measure(np.concatenate(standing), "stature")  # no warning
