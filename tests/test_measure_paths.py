"""Tape lengths along the skin, the measurement table's rules, and per-measurement failure."""

import warnings

import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

import springjax as sj
from springjax import measure_eval, mesh
from springjax import measure_plan as plan
from springjax import measure_table as table
from springjax import measurements as M
from springjax._reference import reference_section, reference_tape
from springjax.measure_eval import _partition
from springjax.population import WEIGHT_MAX, SamplerSettings, sample_population
from springjax.sections import hull_arc, section_extents


def _arc(v, f, i, j, bulge, **kw):
    return float(
        hull_arc(jnp.asarray(v), mesh.edges(f), jnp.asarray(v[i]), jnp.asarray(v[j]), jnp.asarray(bulge), **kw)
    )


def _geodesic(v, f, i, j):
    f = np.asarray(f, np.int64)
    return float(igl.exact_geodesic(v, f, VS=np.array([i], np.int64), VT=np.array([j], np.int64))[0])


def test_a_tape_over_a_sphere_is_its_great_circle():
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    rng = np.random.default_rng(0)
    for _ in range(4):
        i, j = rng.choice(len(v), 2, replace=False)
        great = 0.1 * np.arccos(np.clip(v[i] @ v[j] / 0.01, -1, 1))
        got = _arc(v, f, i, j, (v[i] + v[j]) / 2, max_crossings=2048)
        # The mesh's great circle is a polygon inscribed in the sphere: 0.02% short.
        assert got == pytest.approx(great, rel=5e-4)
        assert got == pytest.approx(_geodesic(v, f, i, j), rel=5e-4)


def test_a_tape_round_a_cylinder_is_close_to_its_helix():
    # The helix is the geodesic; the tape's plane holds the chord and the radial direction, an
    # ellipse arc through the same ends: within 0.05% for turns up to 90 degrees.
    r, k, n = 0.05, 256, 200
    th = np.linspace(0, 2 * np.pi, k, endpoint=False)
    ys = np.linspace(0, 0.4, n)
    v = np.array([[r * np.cos(t), y, r * np.sin(t)] for y in ys for t in th])
    f = np.array([
        face for row in range(n - 1) for i in range(k)
        for face in ([row * k + i, (row + 1) * k + (i + 1) % k, row * k + (i + 1) % k],
                     [row * k + i, (row + 1) * k + i, (row + 1) * k + (i + 1) % k])
    ])  # fmt: skip
    for turn, rise in ((0.5, 0.3), (1.0, 0.3), (1.5, 0.2)):
        i, j = 10 * k, int(10 + rise / 0.4 * (n - 1)) * k + int(turn / (2 * np.pi) * k)
        mid = (v[i] + v[j]) / 2 * np.array([1, 0, 1])
        dth = np.arctan2(v[j, 2], v[j, 0]) - np.arctan2(v[i, 2], v[i, 0])
        helix = np.hypot(r * dth, v[j, 1] - v[i, 1])
        assert _arc(v, f, i, j, mid, max_crossings=2048) == pytest.approx(helix, rel=5e-4)


def test_a_taut_tape_turns_its_plane_to_the_great_circle():
    # A bulge 30° off the great circle's plane gives a small circle's arc, longer than the great
    # circle; the fan of planes about the chord finds the great circle again.
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    i = 10
    j = int(np.argmin(np.abs(v @ v[i])))  # a quarter of the great circle apart
    great = 0.1 * np.arccos(np.clip(v[i] @ v[j] / 0.01, -1, 1))
    off = plan.turned(np, (v[i] + v[j]) / 2, v[i], v[j], -30.0)
    assert _arc(v, f, i, j, off, max_crossings=2048) > 1.02 * great
    fan = [_arc(v, f, i, j, plan.turned(np, off, v[i], v[j], t), max_crossings=2048) for t in plan.TAUT_TURNS]
    assert float(plan.shortest(np, fan)) == pytest.approx(great, rel=2e-3)
    assert float(plan.shortest(np, fan)) < min(fan)  # the parabola's refinement, between two turns


def test_turning_a_bulge_keeps_it_across_the_chord_and_the_shortest_of_a_fan_is_its_parabolas():
    a, b, bulge = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.3, 1.0, 0])
    assert plan.turned(np, bulge, a, b, 0.0) is bulge
    np.testing.assert_allclose(plan.turned(np, bulge, a, b, 90.0), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(plan.turned(np, bulge, a, b, -45.0), [0, 0.5**0.5, -(0.5**0.5)], atol=1e-12)
    # Samples of (θ − 0.3)² + 2 at θ = −2 … 2: the parabola through the least and its neighbours is exact.
    fan = [(t - 0.3) ** 2 + 2.0 for t in (-2.0, -1.0, 0.0, 1.0, 2.0)]
    assert float(plan.shortest(np, fan)) == pytest.approx(2.0, abs=1e-12)
    assert float(plan.shortest(jnp, [jnp.asarray(x) for x in fan])) == pytest.approx(2.0, abs=1e-6)
    assert plan.shortest(np, [3.0, 2.0, 1.0]) == 1.0  # the least at the fan's end of a straight fan: itself
    assert plan.shortest(np, [1.0, 1.1, 2.0, 3.0]) == 1.0
    assert plan.shortest(np, [2.0, 1.5]) == 1.5
    assert plan.shortest(np, [0.7]) == 0.7
    assert np.isnan(plan.shortest(np, [1.0, np.nan, 2.0]))
    g = jax.grad(lambda f: plan.shortest(jnp, list(f)))(jnp.asarray([3.0, 1.0, 2.0, 5.0]))
    assert float(jnp.sum(g)) == pytest.approx(1.0)  # a shift of every arc shifts the tape alike


def test_the_shortest_of_a_fan_does_not_jump_where_the_least_arc_changes_turn():
    # A taut tape's arc is what a fit's step moves: it must not jump where the least arc moves
    # from one plane of the fan to the next. Arcs of a valley (centimetres, as on a body) moving
    # across the fan, and random fans within millimetres of each other, perturbed by 1 µm: the
    # least arc's own parabola alone jumped by 1.8 mm, and by 107 µm per µm on one random fan.
    turns = np.arange(5.0)
    valley = [
        float(plan.shortest(np, list(0.3 + 1e-2 * np.abs(turns - x) ** 1.5 + 1e-3 * np.sin(3 * turns))))
        for x in np.linspace(-1.5, 5.5, 7001)
    ]
    assert np.max(np.abs(np.diff(valley))) < 2e-4
    rng = np.random.default_rng(7)
    ratios = []
    for _ in range(4000):
        f = 0.3 + 2e-3 * rng.normal(size=5)
        df = 1e-6 * rng.normal(size=5)
        ratios.append(abs(plan.shortest(np, list(f + df)) - plan.shortest(np, list(f))) / np.max(np.abs(df)))
    assert max(ratios) < 50


def _link_tape(v, c, m, link):
    """A link's tape as the evaluator reads it: the shortest of its planes (one, or a taut link's fan)."""
    vj = jnp.asarray(v)
    pos = {n: vj[c.landmark_index[n]] for n in m.landmarks}
    rows = plan.link_rows(m, link)
    ends = plan.link_ends(jnp, link, pos, lambda n: plan._ring_normal(jnp, vj, c.ring_faces[n]), rows)
    fan = [
        float(hull_arc(vj[c.link_verts[k]], c.link_edges[k], *e, plan.tape_offsets(m)))
        for k, e in zip(rows, ends, strict=True)
    ]
    return float(plan.shortest(np, fan))


def _grooved_strip(depth):
    """A flat strip (x along, z up) with a V groove of ``depth`` across it at x = 0 (1 cm wide)."""
    xs = np.linspace(-0.1, 0.1, 201)
    zs = np.where(np.abs(xs) < 0.005, -depth * (1 - np.abs(xs) / 0.005), 0.0)
    v = np.array([[x, y, z] for y in (-0.05, 0.05) for x, z in zip(xs, zs, strict=True)])
    f = np.array([face for i in range(200) for face in ([i, i + 1, 202 + i], [i, 202 + i, 201 + i])])
    return v, f


def test_a_tape_bridges_a_groove_as_a_taut_tape_does():
    v, f = _grooved_strip(0.02)
    ends = (0, 200)
    # Over the groove the tape stays straight: 20 cm, not 20 cm + the groove's two 2-cm walls.
    assert _arc(v, f, *ends, (0, 0, 1.0)) == pytest.approx(0.2, abs=1e-9)
    flat, _ = _grooved_strip(0.0)
    assert _arc(flat, f, *ends, (0, 0, 1.0)) == pytest.approx(0.2, abs=1e-9)


def test_a_groove_along_the_path_is_bridged_by_the_tapes_width():
    # A trough running along the path (a spine, a gluteal cleft): the middle plane follows its
    # floor, planes either side (``offsets``) lie on its rims, and the tape spans the rims.
    ys = np.linspace(-0.2, 0.2, 81)  # along the path
    xs = np.linspace(-0.05, 0.05, 41)  # across it
    bump = 0.05 * np.cos(np.pi * ys / 0.4)  # the surface bulges up along the path
    trough = np.where(np.abs(xs) < 0.01, -0.01 * (1 - np.abs(xs) / 0.01), 0.0)
    v = np.array([[x, y, b + t] for y, b in zip(ys, bump, strict=True) for x, t in zip(xs, trough, strict=True)])
    f = np.array([
        face for r in range(80) for c in range(40)
        for face in ([r * 41 + c, r * 41 + c + 1, (r + 1) * 41 + c + 1],
                     [r * 41 + c, (r + 1) * 41 + c + 1, (r + 1) * 41 + c])
    ])  # fmt: skip
    i, j = 20, 80 * 41 + 20  # the trough's floor at both ends
    floor = _arc(v, f, i, j, (0, 0, 1.0))
    wide = _arc(v, f, i, j, (0, 0, 1.0), offsets=(-0.015, 0.0, 0.015))
    rim = np.stack([ys, bump], 1)
    # The floor is the rim lowered by 1 cm: the same length. The wide tape is the hull of the
    # ends and the rim (SciPy's hull, less the chord).
    assert floor == pytest.approx(np.sum(np.linalg.norm(np.diff(rim, axis=0), axis=1)), rel=1e-4)
    ends = np.array([[-0.2, -0.01], [0.2, -0.01]])
    assert wide == pytest.approx(ConvexHull(np.concatenate([rim, ends])).area - 0.4, rel=2e-4)
    assert wide > floor


def _walled_strip(lean, beyond=(0.12, -0.02)):
    """A profile in x-z extruded along y: up from (0, 0) a wall, ``lean`` behind x = 0, then a
    bump down to (0.1, 0), then on to ``beyond``. Returns (vertices, faces, the ends, the profile)."""
    profile = np.array([
        [-0.05, -0.02], [-0.01, -0.005], [0.0, 0.0], [-lean, 0.01], [-lean, 0.02],
        [0.02, 0.03], [0.05, 0.035], [0.08, 0.03], [0.1, 0.0], beyond,
    ])  # fmt: skip
    ys = np.linspace(-0.05, 0.05, 11)
    n = len(profile)
    v = np.array([[x, y, z] for y in ys for x, z in profile])
    f = np.array([
        face for r in range(len(ys) - 1) for i in range(n - 1)
        for face in ([r * n + i, r * n + i + 1, (r + 1) * n + i + 1], [r * n + i, (r + 1) * n + i + 1, (r + 1) * n + i])
    ])  # fmt: skip
    return v, f, (5 * n + 2, 5 * n + 8), profile


def test_a_wall_rising_at_a_tapes_end_is_climbed_on_either_side_of_the_end():
    # Skin that rises steeply at a tape's end (the neck's side at the side neck point) can lean
    # a little past the end. The tape climbs it either way: leaning 0.1 or 0.2 mm behind the end
    # or in front of it reads within 1 mm of the exact hull over the wall, and the two sides
    # meet. Counting only the points between the ends dropped the wall behind the end: 6 mm
    # less, a jump as the wall crossed the end's line.
    bulge = (0.0, 0.3, 1.0)  # a plane oblique to the strip's rows: no vertex but the ends on it
    got = {}
    for lean in (2e-4, 1e-4, -1e-4, -2e-4):
        v, f, (i, j), profile = _walled_strip(lean)
        got[lean] = _arc(v, f, i, j, bulge)
        q = profile * [1.0, np.hypot(1.0, 0.3)]  # the section in the plane: z stretched by √1.09
        exact = ConvexHull(q[2:9]).area - 0.1  # the ends and the skin between them, wall and all
        assert got[lean] == pytest.approx(exact, abs=1e-3)
    assert abs(got[1e-4] - got[-1e-4]) < 5e-4


def test_skin_running_on_past_a_tapes_end_is_not_under_it():
    # Past the end the skin rises again, at 60° to the chord (the buttocks below the back
    # waist): the tape ends at its end and reads as it does where the skin falls away there.
    bulge = (0.0, 0.3, 1.0)
    v, f, (i, j), _ = _walled_strip(-1e-3, beyond=(0.11, 0.017))
    v0, f0, _, _ = _walled_strip(-1e-3)
    assert _arc(v, f, i, j, bulge) == pytest.approx(_arc(v0, f0, i, j, bulge), abs=1e-9)


def test_a_tape_is_differentiable_and_matches_finite_differences():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    e = mesh.edges(f)

    def arc(x):
        # A plane through two vertices of the sphere and its centre holds other vertices (the
        # icosphere's symmetry), where a section has no derivative; a bulge off the centre avoids it.
        return hull_arc(x, e, x[0], x[40], x[0] + x[40] + jnp.array([0.011, 0.023, -0.017]), max_crossings=512)

    x = jnp.asarray(v)
    d = jnp.asarray(np.random.default_rng(1).normal(size=v.shape))
    _, tangent = jax.jvp(arc, (x,), (d,))
    eps = 1e-7
    fd = (arc(x + eps * d) - arc(x - eps * d)) / (2 * eps)
    assert float(tangent) == pytest.approx(float(fd), rel=1e-4)


def test_too_many_crossings_make_a_tape_nan():
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    assert np.isnan(_arc(v, f, 0, 7, v[0] + v[7], max_crossings=64))


@pytest.mark.parametrize(
    ("name", "which"),
    [("arm_length", None), ("back_waist_length", None), ("outside_leg_length", None), ("across_back_width", None),
     ("inside_leg_length", 1), ("neck_base_circumference", 1)],
)  # fmt: skip
def test_tapes_on_convex_stretches_of_the_body_agree_with_exact_geodesics(template, name, which):
    # Where the skin under a tape is convex the taut tape is a geodesic: along the arm, down the
    # back, over the hip, across the back, knee to ankle, round the back of the neck's base
    # (libigl's exact geodesics, whole mesh). In front the neck base tape bridges the hollows
    # above the collarbones, where the geodesic dips into them (on the template 71.8 against
    # 75.7 mm).
    v = np.asarray(template.vertices, np.float64)
    c = M._plan(template)
    m = M.MEASUREMENTS[name]
    tape, geodesic = 0.0, 0.0
    for k, link in enumerate(plan.links(m)):
        if which is not None and k != which:
            continue
        tape += _link_tape(v, c, m, link)
        geodesic += _geodesic(v, template.faces, template.landmarks[link[0]], template.landmarks[link[1]])
    assert tape == pytest.approx(geodesic, rel=0.01)


def test_a_taut_tape_over_the_heaviest_shoulders_is_their_geodesic(template):
    # On the sampler's heaviest body the cervicale-acromion plane by its bulge read 8.6% over
    # the exact geodesic, the side-neck-point one 2.5%: the tape slides over the trapezius.
    v = sample_population(1, seed=7, settings=SamplerSettings(weight=(WEIGHT_MAX, 0.01))).vertices[0]
    v = np.asarray(v, np.float64)
    c = M._plan(template)
    for name in ("cervicale_to_wrist_length", "shoulder_length"):
        m = M.MEASUREMENTS[name]
        link = plan.links(m)[0]
        assert m.taut == (0,)
        geodesic = _geodesic(v, template.faces, template.landmarks[link[0]], template.landmarks[link[1]])
        assert _link_tape(v, c, m, link) == pytest.approx(geodesic, rel=0.01)


def test_the_neck_base_girth_does_not_jump_where_the_neck_meets_the_torso(template):
    # The base of the neck is the neck part's edge. Read level on the neck's faces alone, the
    # planes ran along that edge and crossed a few faces, which came and went: between
    # population bodies 4 and 5 of seed 5 the girth read 458.3 mm at 77% of the way and 412.3 mm
    # at 77.5%. On both parts, in the skin's normal planes and taut, it is a geodesic from
    # landmark to landmark (above) and moves with the body.
    g = np.asarray(sample_population(6, seed=5).vertices[4:6], np.float64)
    near, far = ((1 - s) * g[0] + s * g[1] for s in (0.770, 0.775))
    got = M.measure(np.stack([near, far]), ["neck_base_circumference", "neck_circumference"])
    base = np.asarray(got["neck_base_circumference"], np.float64)
    assert abs(base[1] - base[0]) < 1e-3
    assert base[1] == pytest.approx(reference_tape(far, "neck_base_circumference", template)[0], abs=1e-4)
    assert (base > np.asarray(got["neck_circumference"]) + 0.02).all()


def test_surface_lengths_on_the_template_read_like_a_tape(template):
    m = {
        k: float(x)
        for k, x in M.measure(template.vertices, [n for n, d in M.MEASUREMENTS.items() if d.kind == "surface"]).items()
    }
    straight = M.measure(template.vertices, ["waist_height", "crotch_height", "cervicale_height"])
    assert m["outside_leg_length"] > float(straight["waist_height"])
    assert m["inside_leg_length"] > float(straight["crotch_height"])
    assert m["cervicale_to_wrist_length"] > m["side_neck_to_wrist_length"] > m["arm_length"]
    assert m["neck_to_buttock_length"] > m["back_waist_length"]
    assert 0.3 < m["neck_base_circumference"] < 0.5
    assert 0.5 < m["total_crotch_length"] < 0.9


def _head_crumpled(template):
    """The template with its head folded into ridges at the glabella's height: its plane crosses
    317 edges there, more than the fast path holds (272), and nothing else changes."""
    v = np.array(template.vertices, np.float64)
    head = template.vertex_parts == template.part_index("head")
    glabella_y = v[template.landmarks["glabella"], 1]
    band = head & (np.abs(v[:, 1] - glabella_y) < 0.03)
    v[band, 1] += 0.02 * np.sin(np.arange(band.sum()) * 2.0)
    return v


def test_a_plane_past_the_fast_path_is_taken_by_the_wide_one(template):
    v = _head_crumpled(template)
    c = M._plan(template)
    assert c.slots[plan.section_key(M.MEASUREMENTS["head_circumference"])] < 317
    got = M.Measurer(template, ["head_circumference", "chest_circumference"])(v)
    assert not got.undefined
    want = reference_section(v, "head_circumference", template)[0]
    assert float(got["head_circumference"]) == pytest.approx(want, abs=1e-3)


def test_one_undefined_measurement_leaves_the_others_alone(template, monkeypatch):
    monkeypatch.setattr(plan, "MAX_CROSSINGS", 300)  # the wide path too is short of the crumpled head's 317
    v = _head_crumpled(template)
    names = ["head_circumference", "chest_circumference", "natural_waist_circumference", "arm_length", "weight"]
    measurer = M.Measurer(template, names)
    with pytest.warns(M.UndefinedMeasurementWarning, match="head_circumference"):
        got = measurer(v)
    assert set(got.undefined) == {"head_circumference"} and "crossed more edges" in got.undefined["head_circumference"]
    assert np.isnan(float(got["head_circumference"]))
    clean = measurer(template.vertices)
    for n in names[1:4]:
        assert float(got[n]) == pytest.approx(float(clean[n]), abs=1e-6), n
    with pytest.raises(ValueError, match="head_circumference"):
        measurer(v, on_undefined="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet = measurer(v, on_undefined="ignore")
    assert set(quiet.undefined) == {"head_circumference"}
    with pytest.raises(ValueError, match="on_undefined"):
        measurer(v, on_undefined="skip")
    # In a batch, only the bad body is NaN, and the status says on how many.
    both = measurer(np.stack([template.vertices, v]), on_undefined="ignore")
    assert np.isfinite(float(both["head_circumference"][0])) and "1 of 2 bodies" in both.undefined["head_circumference"]


def test_every_alias_names_one_quantity_and_every_rule_is_complete(template):
    seen = {}
    for m in M.MEASUREMENTS.values():
        for a in (m.name, *m.aliases):
            assert a not in seen, f"{a} names {seen.get(a)} and {m.name}"
            seen[a] = m.name
        assert set(m.landmarks) <= set(template.landmarks), m.name
        assert set(m.parts) <= set(template.part_names), m.name
        assert m.definition
    # The six pairs of one quantity that had two definitions are one measurement each now.
    pairs = [("calf_circumference", "calf_girth"), ("knee_circumference", "knee_girth"),
             ("ankle_circumference", "ankle_girth"), ("upper_arm_circumference", "upper_arm_girth"),
             ("neck_circumference", "neck_girth_tape"), ("thigh_circumference", "max_thigh_circumference")]  # fmt: skip
    for a, b in pairs:
        assert M.resolve_names([a, b]) == (a,)
    assert table.PARAMETER_PARTS["calf_circumference"] == ("calf_l", "calf_r")
    assert tuple(table.PARAMETER_PARTS) == M.SEMANTIC_PARAMETERS
    # The thigh is a real maximum, the ankle a real minimum.
    assert M.MEASUREMENTS["thigh_circumference"].sweep and M.MEASUREMENTS["ankle_circumference"].extremum == "min"


def test_two_names_for_one_quantity_are_refused_with_both_named():
    with pytest.raises(ValueError, match="'calf_circumference' and 'calf' are names of one measurement"):
        table.check_one_name_per_quantity({"calf_circumference": 0.36, "calf": 0.38})
    table.check_one_name_per_quantity(["calf", "ankle"])


def test_a_bad_rule_is_refused_when_the_table_is_built():
    with pytest.raises(ValueError, match="needs 1 bulges"):
        table.Measurement("bad", "surface", "m", ("neck",), "", landmarks=("chin", "nuchale"))
    with pytest.raises(ValueError, match="unknown bulges"):
        table.Measurement("bad", "surface", "m", ("neck",), "", landmarks=("chin", "nuchale"), bulges=("sideways",))
    with pytest.raises(ValueError, match="extremum"):
        table.Measurement(
            "bad", "circumference", "m", ("neck",), "", landmarks=("chin",), plane=("horizontal", 0.0), extremum="mean"
        )
    with pytest.raises(ValueError, match="needs a plane"):
        table.Measurement("bad", "circumference", "m", ("neck",), "", landmarks=("chin",))
    with pytest.raises(ValueError, match="taut names links by position"):
        table.Measurement(
            "bad", "surface", "m", ("neck",), "", landmarks=("chin", "nuchale"), bulges=("up",), taut=(1,)
        )
    with pytest.raises(ValueError, match="not on a wide"):
        table.Measurement(
            "bad", "surface", "m", ("neck",), "", landmarks=("chin", "nuchale"), bulges=("up",), taut=(0,), bridge=0.01
        )
    with pytest.raises(ValueError, match="it needs a bridge"):
        table.Measurement(
            "bad", "surface", "m", ("neck",), "", landmarks=("chin", "nuchale"), bulges=("up",), seat=("crotch", 0.05)
        )


def test_every_measurement_is_defined_on_bodies_far_outside_the_population(small_model):
    # Bodies fitted to statures of 1.40-2.10 m at BMI 16-50, and the model's bodies 4 sd out
    # along each parameter: no plane crosses more edges than the wide path holds.
    targets = {
        "stature": np.array([1.40, 1.40, 2.10, 2.10, 1.60]),
        "weight": np.array([1.40**2 * 16, 1.40**2 * 50, 2.10**2 * 16, 2.10**2 * 50, 1.60**2 * 50]),
    }
    fit = sj.fit_measurements(small_model, targets, uncertainty_for=())
    f = np.asarray(small_model.mean_parameters) + 4 * np.diag(np.asarray(small_model.std_parameters))
    g = np.asarray(small_model.mean_parameters) - 4 * np.diag(np.asarray(small_model.std_parameters))
    bodies = np.concatenate([fit.vertices, np.asarray(small_model.generate(np.concatenate([f, g])))])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an undefined measurement would warn
        got = M.measure(bodies)
    assert not got.undefined
    assert all(np.isfinite(np.asarray(x)).all() for x in got.values())


def test_sections_side_by_side_equal_each_alone(template, monkeypatch):
    # The evaluator pads alike sections and tape links to one class and vmaps them: a padded
    # edge must never cross, and a row must read what it reads alone.
    names = M.resolve_names(
        ["head", "hip_circumference", "knee", "thigh_circumference", "ankle", "shoulder_length", "arm_length"]
    )
    bodies = jnp.asarray(sj.sample_population(3, seed=5).vertices)
    c = M._plan(template)
    got = {}
    for cost in (-1, 10**9):  # no two rows together; every alike pair together
        monkeypatch.setattr(measure_eval, "CLASS_COST", cost)
        one = measure_eval.evaluator(names, c)
        got[cost] = np.asarray(jax.jit(jax.vmap(lambda v, one=one: one(v, 1000.0)))(bodies))
    np.testing.assert_allclose(got[-1], got[10**9], rtol=1e-6, atol=1e-7)


def test_rows_merge_into_classes_only_while_that_is_cheaper():
    # Two equal rows always merge (padding costs nothing); a tiny row and a huge one do not.
    assert _partition([(500, 96), (500, 96)], [0, 0]) == [[0, 1]]
    assert _partition([(100, 32), (20000, 1024)], [0, 0]) == [[0], [1]]
    assert _partition([(500, 96), (500, 96)], [0, 1]) == [[0], [1]]  # other kinds never merge


def test_an_extremum_girth_is_the_extreme_perimeter_of_its_planes(template):
    # The girth is the largest (smallest) hull perimeter over its sweep's planes, each walked as
    # section_extents walks it: so it is continuous in the body, where a pick by a cheaper
    # estimate jumped to another plane's perimeter (2.2 mm on a fitted body's hip, stalling the
    # fit there; on population body 4 of seed 1 the estimate's calf was 0.145 mm short). Population
    # bodies and the heaviest the sampler makes.
    c = M._plan(template)
    heavy = SamplerSettings(weight=(WEIGHT_MAX, 0.01))
    bodies = np.concatenate([sample_population(n, seed=1, settings=s).vertices for n, s in ((5, None), (2, heavy))])
    names = [n for n, m in table.MEASUREMENTS.items() if m.sweep is not None]
    got = M.measure(bodies, names)
    for name in names:
        m = table.MEASUREMENTS[name]
        key = plan.section_key(m)
        verts, edges, nbrs = c.section_verts[key], c.section_edges[key], c.section_neighbours[key]
        for b, v in enumerate(bodies):
            sub = jnp.asarray(v[verts], jnp.float32)
            at = [jnp.asarray(v[template.landmarks[n]], jnp.float32) for n in m.landmarks]
            per = [float(section_extents(sub, edges, *p, neighbours=nbrs)[0]) for p in plan.planes(at, m, jnp)]
            best = max(per) if m.extremum == "max" else min(per)
            assert float(got[name][b]) == pytest.approx(best, abs=2e-5), (name, b)


def test_the_crotch_length_follows_the_midline_between_the_legs_without_jumps(template):
    # Between the legs the torso's faces end at the legs' part boundary about 2 cm either side of
    # the midline, and the faces next to it hang lower than the midline. Read in planes at ±1.5 cm,
    # they came and went as the body changed: on the line between the sampler's two heaviest
    # bodies (seed 1) the total crotch length jumped by 8.4 mm within a 1/2000 of the way. The
    # tape is wide over the seat only and reads the midline band elsewhere: it moves by under
    # 0.1 mm per step there now.
    a, b = sample_population(2, seed=1, settings=SamplerSettings(weight=(WEIGHT_MAX, 0.01))).vertices
    s = np.linspace(0.34, 0.38, 81)[:, None, None]
    got = np.asarray(M.measure((1 - s) * a + s * b, ["total_crotch_length"])["total_crotch_length"])
    assert np.abs(np.diff(got)).max() < 2e-4
    # Outside the seat it reads faces of the midline band only, and over the seat the torso's.
    m = table.MEASUREMENTS["total_crotch_length"]
    read = plan.tape_faces(m, template)
    corners = template.vertices[template.faces[read]]
    crotch = template.vertices[template.landmarks["crotch"]]
    off_midline = np.abs(corners[..., 0]).max(axis=1) >= plan.MIDLINE_BAND
    assert off_midline.any() and (corners[off_midline].mean(axis=1)[:, 1] > crotch[1] + m.seat[1]).all()
    assert plan.tape_offsets(m) == (-m.bridge, 0.0, m.bridge)
