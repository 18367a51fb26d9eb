"""Differentiable body measurements: the paper's 23 semantic parameters and a tape-measure set.

Every measurement is defined once, on the template, by landmarks and parts (the table
:data:`MEASUREMENTS`, rendered in ``docs/measurements.md``), and evaluated in JAX on any
vertex array in correspondence with the template — batched, jit-compiled, differentiable.

Kinds:

* **length** — Euclidean distance between landmarks, or a sum along a chain of them;
* **height** — vertical distance (y) from the floor (the body's lowest vertex) or between
  two landmarks;
* **circumference** — what a tape reads: the perimeter of the *convex hull* of the body's
  cross-section by a plane placed by landmarks on the current body (horizontal planes
  :data:`PLANE_OFFSET` = 0.5 mm above the landmark height, see there), restricted to the
  measurement's parts (one thigh, the upper torso, …); for the upper arm and the underbust,
  only the section's longest piece if it is a closed loop (:attr:`Measurement.pieces`: the
  part's surface can have other pieces in the plane that a tape does not go round). The
  section points are the crossings of the plane with the parts' edges,
  x_e = a + t (b − a), t = d_a / (d_a − d_b), where d = (x − p₀)·n is the signed distance to
  the plane; only edges whose ends lie on opposite sides count (an end on the plane counts).
  The hull's vertices are found as the points of largest ⟨x_e − p₀, u_k⟩ for K directions
  u_k = cos θ_k e₁ + sin θ_k e₂ at half steps; as u_k turns they follow the hull in order,
  and the perimeter is the length of that closed chain,

      P = Σ_k ‖x_{i(k+1)} − x_{i(k)}‖,    i(k) = argmax_e ⟨x_e − p₀, u_k⟩,

  with K = 180: a hull vertex whose exterior angle is under 2° can be stepped over, which
  shortens P by micrometres (0.02 mm at most against an exact hull over 100 population
  bodies, ``benchmarks/measurements.py``).
  The edge set is fixed, the plane moves with the body, so the measure follows the shape instead of a fixed vertex loop;
  gradients flow through the crossing points that span the hull;
* **breadth / depth** — the hull's extent across / along the body: h(0) + h(π) and
  h(π/2) + h(3π/2) of the same section, with h(θ) the largest ⟨x_e − p₀, u(θ)⟩ (the paper's
  "breadth" and "thickness");
* **volume / weight** — the enclosed volume by the divergence theorem, V = Σ_f (a·(b×c))/6;
  weight = density × V with the density a setting (default 1000 kg/m³, water: whole-body
  densities are 985–1060 kg/m³, so this errs by at most ~6%).

A **maximum** girth (maximum hip, maximum calf, maximum thigh) is the largest of the girths
of several parallel planes spread over the stated range (a smooth-enough max: the gradient
goes to the winning plane). The winner is picked by each plane's Cauchy estimate
P ≈ (2π/K) Σ_k h(θ_k), cheaper than the hull walk and within 0.04 mm of it.
"""

import dataclasses
import difflib
import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import mesh
from ._limits import SETUPS
from ._threads import run_calls
from ._typing import AnyArray
from .template import Template, load_template
from .units import body_height_hint

__all__ = [
    "MEASUREMENTS",
    "SEMANTIC_PARAMETERS",
    "TAPE_MEASURES",
    "Measurement",
    "Measurer",
    "edge_neighbours",
    "measure",
    "measurement_names",
    "resolve_names",
    "restricted_evaluator",
    "section_extents",
]

N_DIRECTIONS = 180
MAX_CROSSINGS = 256  # crossing edges a section handles (most: 166, chest, over 400 bodies)
# Horizontal planes sit this far above their landmark height. A plane through a landmark also
# passes through its mirror vertex on a symmetric body, and the section of a polyhedral
# surface is not differentiable where a vertex lies on the plane (the crossed edges change);
# half a millimetre away it is smooth, and a girth changes by far less than that.
PLANE_OFFSET = 5e-4
DEFAULT_DENSITY = 1000.0  # kg/m³


@dataclasses.dataclass(frozen=True)
class Measurement:
    """One measurement definition.

    Attributes:
        name: canonical name (snake_case).
        kind: ``length``, ``height``, ``circumference``, ``breadth``, ``depth`` or ``weight``.
        unit: ``m`` or ``kg``.
        parts: the template parts the measurement belongs to (and, for sections, is cut from).
        definition: the rule in words (rendered in the docs).
        landmarks: landmarks used (a chain for lengths; the plane's anchors for sections).
        plane: for sections, ``("horizontal", frac)`` — a horizontal plane at the height
            ``y(l₀) + frac · (y(l₁) − y(l₀))`` of the first two landmarks (frac 0 with one
            landmark) — or ``("axis", frac)`` — a plane normal to the segment l₀→l₁ through
            the point at ``frac`` along it — or ``("front_back", frac)`` — the plane through
            the points at ``frac`` along l₀→l₁ (in front) and l₂→l₃ (at the back) that
            contains the left–right axis (the neck: level across, tilted front to back).
        sweep: for maximum girths: (from, to, count) offsets of extra planes, as fractions of
            the same landmark interval (horizontal) or of the axis.
        aliases: other names users know it by.
        pieces: for sections, which pieces of the cut count: ``"all"`` (the default), every
            piece, as a tape spans everything of the parts in its plane (the bust, both legs
            below the crotch); ``"largest"``, the longest piece if it is a closed loop (else all
            of them), as a tape goes round one segment where the part's surface has other
            pieces in the plane that are not under it. Over 200 population bodies the
            plane normal to the upper arm also clipped the armpit's edge of the arm's part on
            8.5% of bodies (adding 25 mm on average, 38 mm at most), and the underbust plane
            cut hanging breasts as separate loops on 0.5% (109 mm).
    """

    name: str
    kind: str
    unit: str
    parts: tuple[str, ...]
    definition: str
    landmarks: tuple[str, ...] = ()
    plane: tuple[str, float] | None = None
    sweep: tuple[float, float, int] | None = None
    aliases: tuple[str, ...] = ()
    pieces: str = "all"


def _m(name, kind, parts, definition, landmarks=(), plane=None, sweep=None, aliases=(), unit="m", pieces="all"):
    if pieces not in ("largest", "all"):
        raise ValueError(f"{name}: pieces must be 'largest' or 'all', not {pieces!r}")
    if plane is not None and plane[0] not in ("horizontal", "axis", "front_back"):
        raise ValueError(f"{name}: a plane is 'horizontal', 'axis' or 'front_back', not {plane[0]!r}")
    if plane is not None and plane[0] == "front_back" and (len(landmarks) != 4 or sweep is not None):
        raise ValueError(f"{name}: a front-back plane takes four landmarks (two in front, two at the back), no sweep")
    return Measurement(
        name, kind, unit, tuple(parts), definition, tuple(landmarks), plane, sweep, tuple(aliases), pieces
    )


TORSO = ("upper_torso", "lower_torso")

# The paper's Table I, in its order (L = 23). "check circumference" (21) is read as the
# neck circumference. Sided ones are measured on the body's left.
_SEMANTIC = [
    _m("forearm_length", "length", ["forearm_l"], "radiale to stylion", ["radiale_l", "stylion_l"]),
    _m("upper_arm_length", "length", ["upper_arm_l"], "acromion to radiale", ["acromion_l", "radiale_l"]),
    _m("head_height", "height", ["head"], "vertical, chin (menton) to top of head", ["chin", "top_of_head"]),
    _m(
        "neck_height", "height", ["neck"], "vertical, cervicale to nuchale (back of the neck)", ["cervicale", "nuchale"]
    ),
    _m("thigh_length", "length", ["thigh_l"], "trochanter to lateral knee", ["trochanter_l", "knee_lateral_l"]),
    _m(
        "calf_length",
        "length",
        ["calf_l"],
        "lateral knee to lateral malleolus",
        ["knee_lateral_l", "lateral_malleolus_l"],
    ),
    _m("foot_length", "length", ["foot_l"], "heel to toe tip, in the floor plane", ["heel_l", "toe_tip_l"]),
    _m(
        "head_circumference",
        "circumference",
        ["head"],
        "horizontal, at the glabella",
        ["glabella"],
        ("horizontal", 0.0),
    ),
    _m(
        "upper_arm_circumference",
        "circumference",
        ["upper_arm_l"],
        "normal to the upper arm, half-way acromion-radiale",
        ["acromion_l", "radiale_l"],
        ("axis", 0.5),
        pieces="largest",
        aliases=("biceps_circumference",),
    ),
    _m(
        "forearm_circumference",
        "circumference",
        ["forearm_l"],
        "normal to the forearm, 30% of the way radiale-stylion",
        ["radiale_l", "stylion_l"],
        ("axis", 0.3),
    ),
    _m(
        "chest_breadth",
        "breadth",
        ["upper_torso"],
        "width of the horizontal section at the bust point",
        ["nipple_l"],
        ("horizontal", 0.0),
        aliases=("chest_circumference_breadth",),
    ),
    _m(
        "chest_thickness",
        "depth",
        ["upper_torso"],
        "depth of the horizontal section at the bust point",
        ["nipple_l"],
        ("horizontal", 0.0),
        aliases=("chest_depth", "chest_circumference_thickness"),
    ),
    _m(
        "waist_breadth",
        "breadth",
        TORSO,
        "width of the horizontal section at the natural waist",
        ["omphalion", "nipple_l"],
        ("horizontal", 0.15),
        aliases=("waist_circumference_breadth",),
    ),
    _m(
        "waist_thickness",
        "depth",
        TORSO,
        "depth of the horizontal section at the natural waist",
        ["omphalion", "nipple_l"],
        ("horizontal", 0.15),
        aliases=("waist_depth", "waist_circumference_thickness"),
    ),
    _m(
        "hip_breadth",
        "breadth",
        ("lower_torso", "thigh_l", "thigh_r"),
        "width of the horizontal section at the buttock",
        ["gluteal_l"],
        ("horizontal", 0.0),
        aliases=("hip_circumference_breadth",),
    ),
    _m(
        "hip_thickness",
        "depth",
        ("lower_torso", "thigh_l", "thigh_r"),
        "depth of the horizontal section at the buttock",
        ["gluteal_l"],
        ("horizontal", 0.0),
        aliases=("hip_depth", "hip_circumference_thickness"),
    ),
    _m(
        "thigh_circumference",
        "circumference",
        ["thigh_l"],
        "horizontal, 2 cm below the crotch (left thigh)",
        ["crotch", "knee_lateral_l"],
        ("horizontal", 0.06),
        aliases=("max_thigh_circumference",),
    ),
    _m(
        "knee_circumference",
        "circumference",
        ["thigh_l", "calf_l"],
        "horizontal, at the lateral knee",
        ["knee_lateral_l"],
        ("horizontal", 0.0),
    ),
    _m(
        "calf_circumference",
        "circumference",
        ["calf_l"],
        "maximum over horizontal planes 45-75% up from malleolus to knee",
        ["lateral_malleolus_l", "knee_lateral_l"],
        ("horizontal", 0.45),
        (0.45, 0.75, 7),
    ),
    _m(
        "ankle_circumference",
        "circumference",
        ["calf_l"],
        "horizontal, 25% up from the malleolus to the knee (minimum leg)",
        ["lateral_malleolus_l", "knee_lateral_l"],
        ("horizontal", 0.25),
    ),
    _m(
        "neck_circumference",
        "circumference",
        ["neck"],
        "across the mid-neck: half-way suprasternale-chin (front) and cervicale-nuchale (back) (the paper's 'check')",
        ["suprasternale", "chin", "cervicale", "nuchale"],
        ("front_back", 0.5),
        aliases=("check_circumference", "neck_girth"),
    ),
    _m(
        "shoulder_breadth",
        "length",
        ["upper_torso"],
        "acromion to acromion (biacromial)",
        ["acromion_l", "acromion_r"],
        aliases=("biacromial_breadth",),
    ),
    _m(
        "upper_body_height",
        "height",
        TORSO,
        "vertical, crotch to cervicale",
        ["crotch", "cervicale"],
        aliases=("torso_height",),
    ),
]

_TAPE = [
    _m(
        "stature",
        "height",
        ["head", "foot_l", "foot_r"],
        "vertical, floor to top of head",
        ["top_of_head"],
        aliases=("height", "body_height"),
    ),
    _m(
        "weight",
        "weight",
        PART_ALL := (),
        "enclosed volume x density (1000 kg/m³ by default)",
        unit="kg",
        aliases=("mass", "body_mass"),
    ),
    _m(
        "chest_circumference",
        "circumference",
        ["upper_torso"],
        "horizontal, at the bust point (arms excluded)",
        ["nipple_l"],
        ("horizontal", 0.0),
        aliases=("bust_circumference", "chest", "bust", "chest_girth"),
    ),
    _m(
        "underbust_circumference",
        "circumference",
        ["upper_torso"],
        "horizontal, 35% of the way bust point to navel",
        ["nipple_l", "omphalion"],
        ("horizontal", 0.35),
        pieces="largest",
        aliases=("underbust",),
    ),
    _m(
        "natural_waist_circumference",
        "circumference",
        TORSO,
        "horizontal, 15% of the way navel to bust point",
        ["omphalion", "nipple_l"],
        ("horizontal", 0.15),
        aliases=("waist_circumference", "waist", "natural_waist"),
    ),
    _m(
        "belly_button_waist_circumference",
        "circumference",
        TORSO,
        "horizontal, at the navel (omphalion)",
        ["omphalion"],
        ("horizontal", 0.0),
        aliases=("omphalion_waist_circumference", "belly_waist"),
    ),
    _m(
        "max_hip_circumference",
        "circumference",
        ("lower_torso", "thigh_l", "thigh_r"),
        "maximum over horizontal planes from 40% below to 40% above the buttock point, of the crotch-buttock interval",
        ["gluteal_l", "crotch"],
        ("horizontal", 0.0),
        (-0.4, 0.4, 9),
        aliases=("hip_circumference", "hips", "hip"),
    ),
    _m(
        "gluteal_hip_circumference",
        "circumference",
        ("lower_torso", "thigh_l", "thigh_r"),
        "horizontal, at the buttock point",
        ["gluteal_l"],
        ("horizontal", 0.0),
        aliases=("seat_circumference",),
    ),
    _m(
        "max_thigh_circumference",
        "circumference",
        ["thigh_l"],
        "horizontal, 2 cm below the crotch (left thigh)",
        ["crotch", "knee_lateral_l"],
        ("horizontal", 0.06),
        aliases=("thigh",),
    ),
    _m(
        "knee_girth",
        "circumference",
        ["thigh_l", "calf_l"],
        "horizontal, at the lateral knee",
        ["knee_lateral_l"],
        ("horizontal", 0.0),
        aliases=("knee",),
    ),
    _m(
        "calf_girth",
        "circumference",
        ["calf_l"],
        "maximum over horizontal planes 45-75% up from malleolus to knee",
        ["lateral_malleolus_l", "knee_lateral_l"],
        ("horizontal", 0.45),
        (0.45, 0.75, 7),
        aliases=("calf",),
    ),
    _m(
        "ankle_girth",
        "circumference",
        ["calf_l"],
        "horizontal, 25% up from the malleolus to the knee",
        ["lateral_malleolus_l", "knee_lateral_l"],
        ("horizontal", 0.25),
        aliases=("ankle",),
    ),
    _m(
        "upper_arm_girth",
        "circumference",
        ["upper_arm_l"],
        "normal to the upper arm, half-way acromion-radiale",
        ["acromion_l", "radiale_l"],
        ("axis", 0.5),
        pieces="largest",
        aliases=("upper_arm", "arm_circumference"),
    ),
    _m(
        "wrist_circumference",
        "circumference",
        ["forearm_l", "hand_l"],
        "normal to the forearm, at the stylion",
        ["radiale_l", "stylion_l"],
        ("axis", 0.97),
        aliases=("wrist",),
    ),
    _m(
        "neck_girth_tape",
        "circumference",
        ["neck"],
        "across the mid-neck: half-way suprasternale-chin (front) and cervicale-nuchale (back)",
        ["suprasternale", "chin", "cervicale", "nuchale"],
        ("front_back", 0.5),
        aliases=("neck",),
    ),
    _m(
        "across_back",
        "breadth",
        ["upper_torso"],
        "width of the upper-torso section 3 cm above the armpits (straight)",
        ["axilla_l", "acromion_l"],
        ("horizontal", 0.25),
        aliases=("back_width",),
    ),
    _m(
        "arm_length",
        "length",
        ["upper_arm_l", "forearm_l"],
        "acromion - radiale - stylion (a chain)",
        ["acromion_l", "radiale_l", "stylion_l"],
        aliases=("sleeve_length", "shoulder_elbow_wrist"),
    ),
    _m(
        "shoulder_to_mid_hand",
        "length",
        ["upper_arm_l", "forearm_l", "hand_l"],
        "acromion - radiale - stylion, then half-way stylion-dactylion",
        ["acromion_l", "radiale_l", "stylion_l", "dactylion_l"],
    ),
    _m(
        "inseam",
        "height",
        ["lower_torso"],
        "vertical, floor to crotch",
        ["crotch"],
        aliases=("crotch_height", "inside_leg"),
    ),
    _m(
        "outer_waist_to_floor",
        "height",
        ["lower_torso"],
        "vertical, floor to the iliac crest (side waist)",
        ["iliac_crest_l"],
        aliases=("waist_height",),
    ),
    _m("neck_to_gluteal_hip", "height", TORSO, "vertical, buttock point to cervicale", ["gluteal_l", "cervicale"]),
    _m(
        "natural_waist_rise",
        "height",
        ["lower_torso"],
        "vertical, crotch to the natural waist plane",
        ["crotch", "omphalion", "nipple_l"],
        aliases=("waist_rise",),
    ),
]
del PART_ALL

SEMANTIC_PARAMETERS: tuple[str, ...] = tuple(m.name for m in _SEMANTIC)
TAPE_MEASURES: tuple[str, ...] = tuple(m.name for m in _TAPE)
MEASUREMENTS: dict[str, Measurement] = {m.name: m for m in (*_SEMANTIC, *_TAPE)}
_ALIASES = {a: m.name for m in MEASUREMENTS.values() for a in (m.name, *m.aliases)}


def measurement_names(group: str = "all") -> tuple[str, ...]:
    """Canonical names: ``"semantic"`` (the paper's 23, in order), ``"tape"``, or ``"all"``."""
    if group == "semantic":
        return SEMANTIC_PARAMETERS
    if group == "tape":
        return TAPE_MEASURES
    if group == "all":
        return tuple(MEASUREMENTS)
    raise ValueError(f"group must be 'semantic', 'tape' or 'all', got {group!r}")


def resolve_names(names: str | Sequence[str] | None) -> tuple[str, ...]:
    """Canonical names for ``names`` (aliases accepted); unknown names suggest the nearest."""
    if names is None:
        return tuple(MEASUREMENTS)
    if isinstance(names, str):
        names = [names]
    out = []
    for n in names:
        key = str(n).strip().lower().replace("-", "_").replace(" ", "_")
        if key not in _ALIASES:
            close = difflib.get_close_matches(key, list(_ALIASES), n=3, cutoff=0.5)
            hint = f" Did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"unknown measurement {n!r}.{hint} See springjax.measurements.measurement_names().")
        out.append(_ALIASES[key])
    return tuple(dict.fromkeys(out))


# ---- the section machinery ------------------------------------------------------------------


def section_extents(
    vertices: jax.Array,
    edges: np.ndarray,
    origin: jax.Array,
    normal: jax.Array,
    reference: jax.Array,
    n_directions: int = N_DIRECTIONS,
    max_crossings: int = MAX_CROSSINGS,
    expected_crossings: int | None = None,
    neighbours: np.ndarray | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Hull perimeter, breadth and depth of the section of ``edges`` by a plane.

    Args:
        vertices: (V, 3) positions.
        edges: (E, 2) candidate edges (vertex indices).
        origin: (3,) a point of the plane; normal: (3,) its normal (any length).
        reference: (3,) direction of the in-plane axis e₁ (breadth is measured along e₁, depth
            along e₂ = n × e₁); projected onto the plane and normalised.
        n_directions: K, the directions that find the hull's vertices (see ``_hull_perimeter``).
        max_crossings: the most crossing edges handled; more give NaN.
        expected_crossings: if given, a smaller number of crossing slots tried first (the
            cost is K × slots); a section with more crossings falls back to ``max_crossings``
            (under ``vmap`` both are computed). The result is the same either way.
        neighbours: if given (:func:`edge_neighbours` of ``edges`` and the faces they come
            from), only the longest connected piece of the section counts; otherwise all of it.

    Returns:
        ``(perimeter, breadth, depth)`` of the convex hull of the crossing points (metres).
        With fewer than two crossings the result is 0; with more than ``max_crossings``
        crossing edges it is NaN (see the comment in the code).
    """
    crossing = _crossings(vertices, edges, origin, normal)
    n_cross = crossing[-1]

    def extents(slots):
        q, crosses, valid = _section_points(crossing, len(edges), origin, normal, reference, slots, neighbours)
        perimeter = jnp.where(valid, _hull_perimeter(q, crosses, n_directions), 0.0)
        # Breadth and depth: the support function in the 4 axis directions. Mirrored points
        # tie there; the derivative of the max is then their average (what a central
        # difference measures), which autodiff of the max gives.
        u_axes = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]], dtype=q.dtype)
        axes = jnp.where(valid, jnp.max(_projections(q, crosses, u_axes), axis=1), 0.0)
        return perimeter, axes[0] + axes[2], axes[1] + axes[3]

    out = _fewer_slots_first(extents, n_cross, expected_crossings, max_crossings, len(edges))
    # More crossings than slots would lose hull points, so the result turns NaN instead.
    nan = jnp.asarray(jnp.nan, dtype=out[0].dtype)
    perimeter, breadth, depth = (jnp.where(n_cross > max_crossings, nan, x) for x in out)
    return perimeter, breadth, depth


def _crossings(vertices, edges, origin, normal):
    """The candidate edges' ends, their signed distances to the plane, which cross it, and how many."""
    n = normal / jnp.linalg.norm(normal)
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    da, db = (a - origin) @ n, (b - origin) @ n
    # Half-open sides: an end exactly on the plane counts as a crossing. Planes placed at a
    # landmark's height pass through that landmark's vertex, which is often the extreme point
    # of the section (the buttock point for the hip depth); a strict test would drop it.
    crosses = (da > 0) != (db > 0)
    return a, b, da, db, crosses, jnp.sum(crosses)


def _fewer_slots_first(compute, counts, slots, max_slots, n_edges):
    """``compute(slots)`` where every crossing count fits ``slots``, else ``compute(max_slots)``.

    A ``lax.cond`` (under ``vmap`` both branches run); just ``compute(max_slots)`` where
    ``slots`` is ``None`` or would not be fewer.
    """
    if slots is None or slots >= min(max_slots, n_edges):
        return compute(max_slots)
    return jax.lax.cond(jnp.all(counts <= slots), lambda: compute(slots), lambda: compute(max_slots))


def _section_points(crossing, n_edges, origin, normal, reference, slots, neighbours=None):
    """In-plane points of the ``crossing`` of ``n_edges`` candidates (:func:`_crossings`).

    Returns ``(q, crosses, valid)``: (slots, 2) coordinates along e₁, e₂ (``slots`` of the
    crossing edges: more crossings lose points), which slots hold a crossing that counts
    (with ``neighbours``, those of the longest piece: :func:`_longest_piece`), and whether
    there are at least two.
    """
    a, b, da, db, crosses, n_cross = crossing
    n = normal / jnp.linalg.norm(normal)
    e1 = reference - jnp.dot(reference, n) * n
    e1 = e1 / jnp.linalg.norm(e1)
    e2 = jnp.cross(n, e1)
    keep = jnp.arange(n_edges, dtype=jnp.int32)
    if n_edges > slots:
        # Only crossing edges matter, ~40-170 of the 400-12,000 candidates (measured over 400
        # population bodies): keep `slots` of them before scanning the directions.
        keep = _first_crossings(crosses, slots)
        a, b, da, db = a[keep], b[keep], da[keep], db[keep]
        crosses = jnp.arange(slots) < n_cross  # slot s holds the (s+1)-th crossing edge
    denom = jnp.where(crosses, da - db, 1.0)
    t = jnp.where(crosses, da / denom, 0.5)
    p = a + t[:, None] * (b - a) - origin
    q = jnp.stack([p @ e1, p @ e2], axis=1)
    if neighbours is not None:
        crosses = _longest_piece(q, crosses, keep, neighbours)
        n_cross = jnp.sum(crosses)
    return q, crosses, n_cross >= 2


def _first_crossings(crosses: jax.Array, slots: int, block: int = 48) -> jax.Array:
    """The indices of the first ``slots`` crossing edges, in order (the last edge's where fewer cross).

    Each crossing edge's rank among the crossing edges goes to that slot. The ranks are a
    prefix count by blocks, two small triangular matrix products: XLA's cumulative sum on a
    CPU is a reduce-window, and ``lax.top_k`` of the crossing flags a partial sort per
    plane, both slower. Counts are integers below 2²⁴, so exact in float32 at full precision.
    """
    n = crosses.shape[0]
    x = jnp.pad(crosses.astype(jnp.float32), (0, -n % block)).reshape(-1, block)
    full = jax.lax.Precision.HIGHEST
    within = jnp.matmul(x, jnp.triu(jnp.ones((block, block), jnp.float32)), precision=full)
    before = jnp.matmul(within[:, -1], jnp.triu(jnp.ones((len(x), len(x)), jnp.float32), 1), precision=full)
    rank = (within + before[:, None]).reshape(-1)[:n].astype(jnp.int32) - 1
    index = jnp.arange(n, dtype=jnp.int32)
    return jnp.full((slots,), n - 1, jnp.int32).at[jnp.where(crosses, rank, slots)].set(index, mode="drop")


def _longest_piece(q, crosses, keep, neighbours):
    """Which of the crossing slots belong to the section's longest connected piece.

    A plane crosses 0 or 2 edges of a triangle (ends on the plane count on one side), so
    each crossing edge has one crossing partner in each of its (at most two) faces, and the
    section is a set of closed loops and open chains (cut by a part's boundary). The pieces
    are labelled by pointer doubling over the directed chain steps: after r rounds each step
    knows the smallest slot within 2^r steps ahead, so ⌈log₂ slots⌉ rounds label every piece
    by its smallest slot. The longest piece (sum of its chords) is kept if it is a closed
    loop; if it is open (a part boundary cuts it), every piece is. The choice carries no
    derivative.

    Args:
        q: (S, 2) crossing points; crosses: (S,) which slots hold one; keep: (S,) each slot's
            candidate edge; neighbours: (E, 4) from :func:`edge_neighbours`.
    """
    n_slots, n_edges = q.shape[0], neighbours.shape[0]
    slot = jnp.arange(n_slots, dtype=jnp.int32)
    # Candidate edge -> its slot (-1: not a crossing); index n_edges stands for "none".
    slot_of = jnp.full((n_edges + 1,), -1, jnp.int32).at[jnp.where(crosses, keep, n_edges)].set(slot)
    slot_of = slot_of.at[n_edges].set(-1)
    nb = jnp.asarray(neighbours)[keep]
    nb_slot = slot_of[jnp.where(nb >= 0, nb, n_edges)]
    # The crossing partner through each face: exactly one of the face's two other edges.
    partner = jnp.where(crosses[:, None], jnp.maximum(nb_slot[:, 0::2], nb_slot[:, 1::2]), -1)  # (S, 2)
    # Directed steps d = 2i + port: from slot i through that face to its partner j, then on
    # through j's other face. A chain's end (no partner) steps to itself.
    src = jnp.repeat(slot, 2)
    dst = partner.reshape(-1)
    j = jnp.maximum(dst, 0)
    on = 2 * j + jnp.where(partner[j, 0] == src, 1, 0)
    nxt = jnp.where(dst >= 0, on, jnp.arange(2 * n_slots, dtype=jnp.int32))
    low = jnp.where(dst >= 0, jnp.minimum(src, j), src)
    for _ in range(max(1, int(np.ceil(np.log2(n_slots))))):
        low = jnp.minimum(low, low[nxt])
        nxt = nxt[nxt]
    label = jnp.min(low.reshape(n_slots, 2), axis=1)
    qs = jax.lax.stop_gradient(q)
    chord = jnp.sqrt(jnp.sum((qs[:, None, :] - qs[jnp.maximum(partner, 0)]) ** 2, axis=-1))
    length = jnp.where(crosses, 0.5 * jnp.sum(jnp.where(partner >= 0, chord, 0.0), axis=1), 0.0)
    best = jnp.argmax(jax.ops.segment_sum(length, label, num_segments=n_slots)).astype(label.dtype)
    # An open piece (a chain with an end) means a part boundary cuts the section: the ring of
    # a segment can be broken by a few faces of the neighbouring part, so then every piece counts.
    open_end = crosses & jnp.any(partner < 0, axis=1) & (label == best)
    return jnp.where(jnp.any(open_end), crosses, crosses & (label == best))


def _cauchy_perimeter(crossing, n_edges, origin, normal, reference, n_directions, slots, neighbours=None):
    """The section's perimeter by Cauchy's formula P = ∫ h(θ) dθ on K directions (rectangle rule).

    One pass over the (directions × slots) projections instead of the hull walk's two: what
    picks the plane of a maximum girth. Over 100 population bodies at K = 180 it was within
    0.04 mm of the hull walk, and picked the same plane as the hull walk on every body
    (maximum hip, maximum calf).
    """
    q, crosses, valid = _section_points(crossing, n_edges, origin, normal, reference, slots, neighbours)
    h = jnp.max(_projections(q, crosses, _directions(n_directions, q.dtype)), axis=1)
    return jnp.where(valid, jnp.sum(h) * (2 * jnp.pi / n_directions), 0.0)


def _directions(n_directions, dtype):
    """K unit directions at half steps: (cos θ_k, sin θ_k), θ_k = (k + ½)·2π/K."""
    theta = (jnp.arange(n_directions, dtype=dtype) + 0.5) * (2 * jnp.pi / n_directions)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=1)


def _projections(q, crosses, u):
    # (K, E): directions × crossing points, reduced along the minor axis, which XLA vectorises
    # (the (E, K) column reduction took 1.7× as long). Elementwise, not u @ q.T, so it fuses
    # into the max and no (K, E) array is stored.
    return jnp.where(crosses[None, :], u[:, :1] * q[:, 0] + u[:, 1:] * q[:, 1], -jnp.inf)


def _hull_perimeter(q, crosses, n_directions):
    """Perimeter of the convex hull of the crossing points ``q[crosses]``, by walking its vertices.

    The point of largest q·u_k, for K directions u_k around the circle (at half steps), is a
    hull vertex, and as u_k turns these vertices follow the hull in order. The perimeter is the
    length of that closed chain, Σ_k ‖q[i_{k+1}] − q[i_k]‖ (repeats add 0). A hull vertex whose
    exterior angle α is under the step 2π/K can be stepped over; the chord then replaces two
    edges of lengths a, b, shorter by about ab·α²/(2(a + b)): 3 µm for 1-cm edges at K = 180.
    The indices carry no derivative: the gradient is that of the chain's edge lengths, the
    exact derivative of the hull perimeter wherever the hull's vertex set is locally fixed.
    (Cauchy's formula P = ∫ h(θ) dθ with the same K samples errs by O(P/K²), up to 0.04 mm on
    population girths at K = 180, and needed four times the directions for the same accuracy.)
    """
    p = _projections(jax.lax.stop_gradient(q), crosses, _directions(n_directions, q.dtype))
    h = jnp.max(p, axis=1)
    # The largest index attaining the maximum, found with a second max (XLA's argmax, a
    # variadic reduction, was 6× a max here); -1 only for NaN input.
    slot = jnp.arange(q.shape[0], dtype=jnp.int32)
    i = jnp.maximum(jnp.max(jnp.where(p == h[:, None], slot, -1), axis=1), 0)
    chain = q[i]
    d = jnp.roll(chain, -1, axis=0) - chain
    sq = jnp.sum(d * d, axis=1)
    # Repeated vertices (and distinct crossing points at one position, where the plane meets a
    # vertex) give zero-length steps: their norm has no derivative, so they are masked out.
    moving = sq > 0
    return jnp.sum(jnp.where(moving, jnp.sqrt(jnp.where(moving, sq, 1.0)), 0.0))


# Candidate edges of a section are those of its parts within this distance of the plane(s)
# on the template (or crossing them). Planes are placed by landmarks, so on a body in
# correspondence they cut close to the same ring of edges; 12 cm is several rings of slack.
# The trimesh reference, which slices the whole parts, checks that nothing is lost.
SECTION_BAND = 0.12


def _section_key(m: Measurement) -> tuple:
    return (m.parts, m.landmarks, m.plane, m.sweep, m.pieces)


def edge_neighbours(edges: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """For each edge, the other two edges of each of its faces, as indices into ``edges``.

    What :func:`section_extents` needs to tell the pieces of a section apart.

    Args:
        edges: (E, 2) vertex indices (either order); faces: (F, 3) the faces they come from.

    Returns:
        (E, 4) int32: ``[j₀, k₀, j₁, k₁]``, the other edges of the edge's first and second face
        (−1 where the edge has no such face or the other edge is not in ``edges``; an edge of
        more than two faces keeps two).

    Example:
        >>> edge_neighbours(np.array([[0, 1], [1, 2], [0, 2]]), np.array([[0, 1, 2]]))[0]
        array([ 1,  2, -1, -1], dtype=int32)
    """
    e = np.sort(np.asarray(edges, dtype=np.int64), axis=-1)
    f = np.asarray(faces, dtype=np.int64)
    if e.ndim != 2 or e.shape[1] != 2 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"edge_neighbours needs edges (E, 2) and faces (F, 3), got {e.shape} and {f.shape}")
    nv = int(max(e.max(initial=0), f.max(initial=0))) + 1
    code = e[:, 0] * nv + e[:, 1]
    order = np.argsort(code, kind="stable")
    sorted_code = code[order]
    fe = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1), axis=2)
    fcode = fe[..., 0] * nv + fe[..., 1]  # (F, 3)
    pos = np.clip(np.searchsorted(sorted_code, fcode), 0, max(len(code) - 1, 0))
    idx = np.where(sorted_code[pos] == fcode, order[pos], -1) if len(code) else np.full(fcode.shape, -1)
    # One row per (face, corner edge) in ``edges``: the edge and the face's other two.
    own = idx.reshape(-1)
    others = np.stack([idx[:, [1, 2]], idx[:, [2, 0]], idx[:, [0, 1]]], axis=1).reshape(-1, 2)
    hit = own >= 0
    own, others = own[hit], others[hit]
    by = np.argsort(own, kind="stable")
    own, others = own[by], others[by]
    rank = np.arange(len(own)) - np.searchsorted(own, own)  # the how-many-th face of its edge
    two = rank < 2
    out = np.full((len(e), 4), -1, dtype=np.int32)
    out[own[two], 2 * rank[two]] = others[two, 0]
    out[own[two], 2 * rank[two] + 1] = others[two, 1]
    return out


def _planes(lm: list, m: Measurement, xp) -> list[tuple]:
    """(origin, normal, in-plane reference) of each plane of a section measurement.

    ``lm`` holds the positions of ``m.landmarks``; ``xp`` is ``numpy`` or ``jax.numpy``.
    """
    if m.plane is None:
        raise ValueError(f"{m.name} is not a section measurement: it has no plane")
    mode, frac = m.plane
    fracs = [frac] if m.sweep is None else [float(x) for x in np.linspace(*m.sweep)]  # weak-typed scalars
    if mode == "horizontal" and len(lm) == 1 and m.sweep is not None:
        raise ValueError(f"{m.name}: a sweep needs two landmarks")
    dtype = lm[0].dtype
    out = []
    for fr in fracs:
        if mode == "horizontal":
            y = lm[0][1] if len(lm) == 1 or fr == 0 else lm[0][1] + fr * (lm[1][1] - lm[0][1])
            y = y + PLANE_OFFSET
            # Perimeter, breadth and depth do not depend on where in the plane the origin is.
            origin = xp.zeros(3, dtype=dtype).at[1].set(y) if xp is jnp else np.array([0.0, y, 0.0])
            out.append((origin, xp.array([0.0, 1.0, 0.0], dtype=dtype), xp.array([1.0, 0.0, 0.0], dtype=dtype)))
        elif mode == "front_back":
            # Through the front and back points, level across: the neck's axis leans ~20°
            # forward, and a horizontal plane half-way up the front of the neck ran below the
            # cervicale on 89% of 300 population bodies, through the trapezius on 12% (a
            # 48-57 cm "neck"); this plane is within 4.5° of normal to the neck's axis on average.
            front = lm[0] + fr * (lm[1] - lm[0])
            back = lm[2] + fr * (lm[3] - lm[2])
            across = xp.array([1.0, 0.0, 0.0], dtype=dtype)
            out.append((front, xp.cross(back - front, across), across))
        else:
            axis = lm[1] - lm[0]
            # e₁ across the limb, in the plane spanned by the limb axis and the vertical.
            out.append((lm[0] + fr * axis, axis, xp.cross(axis, xp.array([0.0, 0.0, 1.0], dtype=dtype))))
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class _Compiled:
    """Index arrays of every measurement on one template (built once), or on a vertex subset."""

    landmark_index: dict[str, int]
    section_edges: dict[tuple, np.ndarray]
    faces: np.ndarray
    floor_index: np.ndarray | None = None  # vertices that can be lowest; None: all of them
    # Crossing slots to try first per section: twice the template's crossings, rounded up to 32
    # (over 400 population bodies a section crossed at most 1.64x the template's edges). Only
    # the restricted evaluators try them (fits run one body at a time); measure() does not, as
    # under vmap both tries would run.
    section_slots: dict[tuple, int] = dataclasses.field(default_factory=dict)
    try_fewer_slots: bool = False
    # Per section, edge_neighbours() of its candidate edges where only the longest piece counts.
    section_neighbours: dict[tuple, np.ndarray | None] = dataclasses.field(default_factory=dict)


def _compiled(template: Template) -> _Compiled:
    """The index arrays of every measurement on ``template``, built once per template and kept
    in :data:`springjax._limits.SETUPS`."""
    return SETUPS.get("indices", template, None, lambda: _build_indices(template))


def _build_indices(template: Template) -> _Compiled:
    v = np.asarray(template.vertices, dtype=np.float64)
    edges, slots, neighbours = {}, {}, {}
    for m in MEASUREMENTS.values():
        key = _section_key(m)
        if m.plane is None or key in edges:
            continue
        most = 0
        sel = np.isin(template.face_parts, [template.part_index(p) for p in m.parts])
        f = template.faces[sel]
        e = mesh.edges(f)
        keep = np.zeros(len(e), dtype=bool)
        for origin, normal, _ in _planes([v[template.landmarks[n]] for n in m.landmarks], m, np):
            d = (v - origin) @ (normal / np.linalg.norm(normal))
            da, db = d[e[:, 0]], d[e[:, 1]]
            keep |= (np.minimum(np.abs(da), np.abs(db)) < SECTION_BAND) | ((da > 0) != (db > 0))
            most = max(most, int(((da > 0) != (db > 0)).sum()))
        edges[key] = e[keep].astype(np.int32)
        slots[key] = -(-2 * most // 32) * 32
        neighbours[key] = edge_neighbours(edges[key], f) if m.pieces == "largest" else None
    return _Compiled(
        dict(template.landmarks),
        edges,
        np.asarray(template.faces),
        section_slots=slots,
        section_neighbours=neighbours,
    )


def _section(v, m: Measurement, c: _Compiled):
    """(perimeter, breadth, depth) of a section measurement; the largest girth for sweeps."""
    lm = [v[c.landmark_index[n]] for n in m.landmarks]
    edges = c.section_edges[_section_key(m)]
    slots = c.section_slots[_section_key(m)] if c.try_fewer_slots else MAX_CROSSINGS
    nbrs = c.section_neighbours[_section_key(m)]
    extents = functools.partial(section_extents, expected_crossings=slots, neighbours=nbrs)
    planes = _planes(lm, m, jnp)
    if len(planes) == 1:
        return extents(v, edges, *planes[0])
    # The derivative of the largest girth is that of the winning plane: find it without
    # derivatives, then section that plane again with them: a gradient pass through one plane
    # instead of all of them (measured: 9 planes of the maximum hip). The winner is the plane
    # of largest Cauchy estimate (one pass over the directions instead of the hull walk's
    # two), the planes sectioned together (vmapped) with one test of whether they all fit the
    # first slot count.
    stacked = [jnp.stack([p[i] for p in planes]) for i in range(3)]
    still_v, (origins, normals, refs) = jax.lax.stop_gradient((v, stacked))

    crossing = jax.vmap(lambda o, n: _crossings(still_v, edges, o, n))(origins, normals)
    counts = crossing[-1]

    def perimeters(slots):
        return jax.vmap(lambda c, o, n, r: _cauchy_perimeter(c, len(edges), o, n, r, N_DIRECTIONS, slots, nbrs))(
            crossing, origins, normals, refs
        )

    per = _fewer_slots_first(perimeters, counts, slots, MAX_CROSSINGS, len(edges))
    best = jnp.argmax(jnp.where(counts > MAX_CROSSINGS, jnp.inf, per))  # an overflow wins: NaN
    origin, normal, reference = (x[best] for x in stacked)
    return extents(v, edges, origin, normal, reference)


def _evaluate_one(v, m: Measurement, c: _Compiled, density, sections: dict):
    lm = {n: v[c.landmark_index[n]] for n in m.landmarks}
    floor = jnp.min(v[:, 1] if c.floor_index is None else v[c.floor_index, 1])
    if m.kind == "weight":
        f = c.faces
        a, b, cc = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        return density * jnp.sum(jnp.einsum("ij,ij->i", a, jnp.cross(b, cc))) / 6.0
    if m.kind in ("circumference", "breadth", "depth"):
        key = _section_key(m)
        if key not in sections:  # circumference, breadth and depth of one plane: one section
            sections[key] = _section(v, m, c)
        per, breadth, depth = sections[key]
        return {"circumference": per, "breadth": breadth, "depth": depth}[m.kind]
    pts = [lm[n] for n in m.landmarks]
    if m.kind == "height":
        if m.name == "natural_waist_rise":
            waist = lm["omphalion"][1] + 0.15 * (lm["nipple_l"][1] - lm["omphalion"][1])
            return waist - lm["crotch"][1]
        if len(pts) == 1:
            return pts[0][1] - floor
        return pts[1][1] - pts[0][1]
    if m.name == "foot_length":
        d = pts[1] - pts[0]
        return jnp.sqrt(d[0] ** 2 + d[2] ** 2)
    if m.name == "shoulder_to_mid_hand":
        chain = sum(jnp.linalg.norm(pts[i + 1] - pts[i]) for i in range(2))
        return chain + 0.5 * jnp.linalg.norm(pts[3] - pts[2])
    return sum(jnp.linalg.norm(pts[i + 1] - pts[i]) for i in range(len(pts) - 1))


def _evaluator(names: tuple[str, ...], c: _Compiled):
    """``one(v, density)`` → (len(names),) measurements of one body, on the vertices ``c`` indexes."""
    ms = [MEASUREMENTS[n] for n in names]

    def one(v, density):
        sections: dict = {}
        return jnp.stack([_evaluate_one(v, m, c, density, sections) for m in ms])

    return one


def restricted_evaluator(
    names: Sequence[str], template: Template, floor_vertices: np.ndarray
) -> tuple[np.ndarray, Callable[[jax.Array, jax.Array], jax.Array]]:
    """The vertices a set of measurements reads, and an evaluator on just those.

    A girth reads only the edges near its plane and the landmarks that place it; a length
    reads its landmarks. Inside an optimisation that generates the body as a linear function
    of a few unknowns, generating and differentiating only these vertices is much cheaper than
    the whole mesh (:func:`springjax.fit_measurements` does this).

    Args:
        names: measurement names or aliases.
        template: the template the bodies correspond to.
        floor_vertices: template vertex indices among which the lowest vertex lies (the
            floor of the heights; :func:`measure` takes the lowest of all vertices).

    Returns:
        ``(index, one)``: sorted vertex indices (all of them if ``weight`` is asked), and
        ``one(v_sub, density)`` → (len(names),) array for ``v_sub = vertices[index]``.

    Example:
        >>> t = load_template()
        >>> index, one = restricted_evaluator(["stature"], t, t.floor_vertices)
        >>> abs(float(one(jnp.asarray(t.vertices[index]), 1000.0)[0]) - t.stature) < 1e-6
        True
    """
    canon = resolve_names(list(names))
    c = _compiled(template)
    ms = [MEASUREMENTS[n] for n in canon]
    floor_vertices = np.asarray(floor_vertices, dtype=np.int64)
    if any(m.kind == "weight" for m in ms):
        index = np.arange(template.n_vertices)
    else:
        # Only a height above the floor reads the floor vertices (not a height between landmarks).
        from_floor = [m.kind == "height" and len(m.landmarks) == 1 for m in ms]
        need = [floor_vertices] if any(from_floor) else []
        need += [np.asarray([c.landmark_index[n] for n in m.landmarks], dtype=np.int64) for m in ms]
        need += [c.section_edges[_section_key(m)].ravel().astype(np.int64) for m in ms if m.plane is not None]
        index = np.unique(np.concatenate(need))
    position = np.full(template.n_vertices, -1, dtype=np.int64)
    position[index] = np.arange(len(index))
    sub = _Compiled(
        landmark_index={n: int(position[i]) for n, i in c.landmark_index.items() if position[i] >= 0},
        section_edges={
            _section_key(m): position[c.section_edges[_section_key(m)]].astype(np.int32)
            for m in ms
            if m.plane is not None
        },
        faces=position[c.faces] if len(index) == template.n_vertices else np.zeros((0, 3), np.int64),
        floor_index=position[floor_vertices] if np.all(position[floor_vertices] >= 0) else None,
        section_slots=c.section_slots,
        try_fewer_slots=True,
        section_neighbours=c.section_neighbours,
    )
    return index, _evaluator(canon, sub)


# A compiled measurement program is specialised to its batch size, and each costs seconds to
# compile and ~1,300 memory maps of machine code (see springjax._limits). So bodies go through
# in chunks of MEASURE_CHUNK and a last, smaller chunk is padded to a power of two: any number
# of bodies needs at most 7 programs per set-up.
MEASURE_CHUNK = 64


def _in_chunks(fn, flat: jax.Array, density: jax.Array) -> jax.Array:
    """``fn(flat, density)`` in chunks of :data:`MEASURE_CHUNK` bodies, the last one padded
    with copies of its last body to a power of two; on one thread per core (concrete arrays)."""
    n = flat.shape[0]
    if n == 0:
        return fn(flat, density)

    def run(call):
        lo, hi = call
        part, size = flat[lo:hi], 1 << (hi - lo - 1).bit_length()
        if size > hi - lo:
            part = jnp.concatenate([part, jnp.broadcast_to(part[-1:], (size - (hi - lo), *part.shape[1:]))])
        return fn(part, density)[: hi - lo]

    calls = [(lo, min(lo + MEASURE_CHUNK, n)) for lo in range(0, n, MEASURE_CHUNK)]
    traced = isinstance(flat, jax.core.Tracer) or isinstance(density, jax.core.Tracer)
    parts = [run(c) for c in calls] if traced else run_calls(run, calls)
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts)


def _check(vertices, template: Template):
    shape = jnp.shape(vertices)
    if len(shape) < 2 or shape[-2:] != (template.n_vertices, 3):
        raise ValueError(f"vertices must have shape (..., {template.n_vertices}, 3) to match the template, got {shape}")
    if isinstance(vertices, jax.core.Tracer):
        return
    v = np.asarray(vertices)
    if not np.issubdtype(v.dtype, np.floating):
        raise ValueError(f"vertices must be floating point, got {v.dtype}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or Inf values")
    height = v[..., 1].max(axis=-1) - v[..., 1].min(axis=-1)
    if (height > 3.0).any() or (height < 0.3).any():
        bad = float(np.ravel(height)[np.argmax(np.abs(np.log(np.ravel(height) / 1.7)))])
        raise ValueError(
            f"a body is {bad:g} tall, which looks like the wrong unit{body_height_hint(bad)}; expected metres"
        )


class Measurer:
    """Measurements of bodies in correspondence with one template, set up once and then called.

    Set-up resolves the names, builds the index arrays the measurements read (each section's
    candidate edges, the landmarks) and one jit-compiled program over a chunk of bodies; each
    call then validates the bodies and runs that program (compiled once per chunk size). The
    definitions are :data:`MEASUREMENTS`' (see the module docstring for the equations).
    :func:`measure` is the one-shot form; keep a ``Measurer`` to measure many batches.

    Args:
        template: the template the bodies correspond to (the default template).
        names: measurement names or aliases; all of them by default.

    Example:
        >>> measurer = Measurer(load_template(), ["stature", "waist"])
        >>> measurer.names
        ('stature', 'natural_waist_circumference')
        >>> m = measurer(load_template().vertices)
        >>> round(float(m["stature"]), 2)
        1.67
    """

    def __init__(self, template: Template | None = None, names: str | Sequence[str] | None = None):
        self.template = template or load_template()
        self.names = resolve_names(names)
        one = _evaluator(self.names, _compiled(self.template))

        def batched(flat, density):
            # Bodies go through in small groups (lax.map) so memory stays bounded for any batch.
            return jax.lax.map(lambda x: one(x, density), flat, batch_size=8)

        # lax.map outside jit would re-trace and recompile on every call.
        self.program = jax.jit(batched)

    def __call__(
        self, vertices: Float[AnyArray, "*batch V 3"], *, density: float | int = DEFAULT_DENSITY
    ) -> dict[str, Float[Array, "*batch"]]:
        """``{name: (…) array}`` in metres (weight in kilograms), in :attr:`names` order.

        Args:
            vertices: (…, V, 3) bodies in metres; any leading batch dimensions.
            density: body density for ``weight``, kg/m³.

        Raises:
            ValueError: wrong shape, NaN, a unit that looks wrong, a density out of range, or
                a section the body makes undefined.
        """
        t = self.template
        _check(vertices, t)
        if not 100 <= float(density) <= 5000:
            raise ValueError(f"density must be in kg/m³ (a body is about 1000), got {density}")
        v = jnp.asarray(vertices)
        if not jnp.issubdtype(v.dtype, jnp.floating):
            v = v.astype(jnp.float32)
        d = jnp.asarray(density, dtype=v.dtype)
        lead = v.shape[:-2]
        flat = v.reshape(-1, t.n_vertices, 3)
        vals = _in_chunks(self.program, flat, d).reshape(*lead, len(self.names))
        if not isinstance(vals, jax.core.Tracer) and bool(jnp.isnan(vals).any()):
            bad = [n for i, n in enumerate(self.names) if bool(jnp.isnan(vals[..., i]).any())]
            raise ValueError(
                f"measurements {bad} are undefined on this body: a cutting plane crossed more edges than "
                "springjax allows for a section; is the body in correspondence with the template?"
            )
        return {n: vals[..., i] for i, n in enumerate(self.names)}


def measure(
    vertices: Float[AnyArray, "*batch V 3"],
    names: str | Sequence[str] | None = None,
    *,
    density: float | int = DEFAULT_DENSITY,
    template: Template | None = None,
) -> dict[str, Float[Array, "*batch"]]:
    """Measure bodies in correspondence with the template: the one-shot form of :class:`Measurer`.

    The set-up for ``(template, names)`` is kept in :data:`springjax._limits.SETUPS`, so calling
    this again with the same names runs the compiled program instead of compiling it again.

    Args:
        vertices: (…, V, 3) in metres; any leading batch dimensions.
        names: measurement names or aliases (see :data:`MEASUREMENTS`); all by default.
        density: body density for ``weight``, kg/m³.
        template: the template the vertices correspond to (the default template).

    Returns:
        ``{name: (…) array}`` in metres (weight in kilograms), in the order asked.

    Raises:
        ValueError: wrong shape, NaN, a unit that looks wrong, unknown names.

    Example:
        >>> m = measure(load_template().vertices, ["stature", "waist"])
        >>> sorted(m)
        ['natural_waist_circumference', 'stature']
    """
    t = template or load_template()
    canon = resolve_names(names)
    measurer = SETUPS.get("measure", t, canon, lambda: Measurer(t, canon))
    return measurer(vertices, density=density)
