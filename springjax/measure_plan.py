"""From the measurement table to geometry on a body: planes, tape paths, compiled index arrays.

For each :class:`~springjax.measure_table.Measurement` this module places its planes by its
landmarks on the current body (:func:`planes`), picks on the template, once, the candidate
edges each plane or tape link can cross (:class:`Plan`); :mod:`springjax.measure_eval`
evaluates one body by it, calling the pure geometry of :mod:`springjax.sections`:

* **height**: y(landmark) − y_floor, with y_floor the lowest vertex (of the floor vertices in a
  fit); y(l₁) − y(l₀) between two landmarks; or the plane's level y(l₀) + frac·(y(l₁) − y(l₀))
  above the floor (the waist height is the waist girth's level);
* **length**: Σ ‖l_{i+1} − l_i‖ along the chain (in the floor plane where ``horizontal``; the last
  link times ``last_fraction``);
* **surface**: Σ arc(l_i, l_{i+1}) of :func:`~springjax.sections.hull_arc` over the links (and
  back to l₀ where ``closed``), plus y(l_last) − y_floor where ``to_floor``. A link bulges to a
  body axis, or to the sum of the unit surface normals at its ends n̂(l_i) + n̂(l_{i+1}) (each the
  area-weighted normal of the vertex's faces). A ``taut`` link is read in each plane of a fan
  turned about its chord (:func:`turned`, by :data:`TAUT_TURNS`), and its arc is the fan's
  :func:`shortest`;
* **circumference / breadth / depth**: :func:`~springjax.sections.section_extents` of the plane;
  an extremum girth is the largest (or smallest) perimeter over the planes of its sweep: each is
  sectioned without derivatives, and the extreme one again with them;
* **weight**: density × V, V = Σ_f a·(b × c)/6 (the divergence theorem; outward faces); for a
  quad's two triangles (a, b, c) and (a, c, d), a·(b × c + c × d)/6, which reads each corner once.

Horizontal planes sit :data:`PLANE_OFFSET` above their level: a plane through a landmark also
passes through its mirror vertex, and a section is not differentiable where a vertex lies on
the plane; half a millimetre away it is smooth, and a girth changes by far less than that.
"""

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from . import mesh, validate
from .measure_table import BULGES, MEASUREMENTS, Measurement, resolve_names
from .sections import MAX_CROSSINGS, edge_neighbours
from .template import Template

__all__ = [
    "MIDLINE_BAND",
    "PLANE_OFFSET",
    "SECTION_BAND",
    "TAUT_BLEND",
    "TAUT_TURNS",
    "Plan",
    "facing_away",
    "link_ends",
    "planes",
    "restricted_plan",
    "section_faces",
    "shortest",
    "tape_faces",
    "turned",
]

PLANE_OFFSET = 5e-4
# Candidate edges of a tape link are those of its parts within this distance of its plane(s) on
# the template (or crossing them); a section's are within its Measurement.band. Planes are
# placed by landmarks, so on a body in correspondence they cut close to the same ring of edges;
# 12 cm is several rings of slack. The trimesh reference, which slices the whole parts, checks
# that nothing is lost.
SECTION_BAND = 0.12
RESTRICTED_WIDE_SLOTS = 256
# A tape link's candidates: also within this distance of the strip between its ends.
LINK_MARGIN = 0.06
# A tape with a seat (Measurement.seat) reads, outside its seat, the faces whose corners all lie
# within this distance of the template's mid-sagittal plane (x = 0): the middle of the torso's
# strip between the legs. The strip's edges (the legs' part boundary) lie 1.8-2.6 cm out on the
# template, the faces next to them hanging below the midline; neither the tape's middle plane
# nor its side planes at ±1.5 cm cut the band's edges.
MIDLINE_BAND = 0.01
# The turns (degrees, about the chord, from the bulge's plane) of a taut link's fan of planes. On
# the sampler's 20 extreme bodies the shortest cervicale-acromion arc lay 10-20° from the bulge's
# plane on most, and 50° on the heaviest (there the bulge's own plane read 8.6% long); the fan
# holds the bulge's own plane, so a taut link never reads longer than it did without one.
TAUT_TURNS = (-20.0, 0.0, 20.0, 40.0, 60.0)
# Fan arcs within this much of the least are blended (:func:`shortest`). On 40 population bodies
# the cervicale-to-acromion fan's two least arcs were within it on 23, where the blend moved the
# tape by 0.18 mm at most against the least arc's parabola alone; at 0.25 mm 13 were, 0.11 mm.
TAUT_BLEND = 5e-4  # metres


def section_key(m: Measurement) -> tuple:
    """Measurements with one key are one section (a girth, its breadth and depth)."""
    return (m.parts, m.landmarks, m.plane, m.sweep, m.extremum, m.pieces, m.reach, m.facing_out)


def section_faces(m: Measurement, template: Template) -> np.ndarray:
    """(F,) which of the template's faces the section ``m`` cuts: its parts' faces; with a
    :attr:`~springjax.measure_table.Measurement.reach` r only those whose corners x all lie
    within r of the neck's axis on the template, ‖(x − c) − ((x − c)·n̂) n̂‖ < r, with n̂ the
    template plane's unit normal and c the middle of its front and back points; with
    :attr:`~springjax.measure_table.Measurement.facing_out` only those that face away from the
    line a→b through its two landmarks on the template (:func:`facing_away`).

    The selection is made once, on the template, so the section stays a continuous function of
    the body (no face comes or goes as the body changes).

    Example:
        >>> from springjax.measure_table import MEASUREMENTS
        >>> from springjax.template import load_template
        >>> t = load_template()
        >>> neck = section_faces(MEASUREMENTS["neck_circumference"], t)
        >>> bool(neck.sum() < (t.face_parts == t.part_index("neck")).sum())  # not the shoulder tops
        True
    """
    sel = np.isin(template.face_parts, [template.part_index(p) for p in m.parts])
    v = np.asarray(template.vertices, dtype=np.float64)
    lm = [v[template.landmarks[n]] for n in m.landmarks]
    if m.facing_out:
        sel = sel & facing_away(template, lm[0], lm[1])
    if m.reach is None or m.plane is None:  # a reach comes with a front-back plane (checked)
        return sel
    (_, normal, _), *_ = planes(lm, m, np)
    n = normal / np.linalg.norm(normal)
    rel = v - 0.5 * sum(_front_back(lm, m.plane[1]))
    near = np.linalg.norm(rel - np.outer(rel @ n, n), axis=1) < m.reach
    return sel & near[np.asarray(template.faces)].all(axis=1)


def facing_away(template: Template, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F,) which of the template's faces face away from the line through ``a`` and ``b``: the mean
    over a face's corners of n̂_v·r̂_v is positive, with n̂_v the vertex's normal (the area-weighted
    sum of its faces' normals, normalised) and r̂_v the unit offset of the vertex from the line,
    r_v = (x_v − a) − ((x_v − a)·û) û, û = (b − a)/‖b − a‖.

    Skin round a limb faces away from the limb's line; the side of the torso under the armpit,
    which the upper arm's part also holds, faces the arm. Vertex normals average a face's
    neighbours, so the selection's edge is less ragged than one by face normals (on the
    continuity benchmark's lines the upper arm girth jumped on 3 lines, not 5). The line through
    the acromion and the radiale runs along the arm's outer side; through the centre of the arm's
    section the torso's front and back by the armpit faced away from it too (jumps on 7 lines).

    Example:
        >>> from springjax.template import load_template
        >>> t = load_template()
        >>> v = np.asarray(t.vertices, np.float64)
        >>> out = facing_away(t, v[t.landmarks["acromion_l"]], v[t.landmarks["radiale_l"]])
        >>> arm = t.face_parts == t.part_index("upper_arm_l")
        >>> bool(0.9 < out[arm].mean() < 1.0)  # the arm's skin, less the torso's side by the armpit
        True
    """
    axis = (b - a) / np.linalg.norm(b - a)
    off = np.asarray(template.vertices, dtype=np.float64) - a
    off = off - np.outer(off @ axis, axis)
    facing = np.einsum("vi,vi->v", template.vertex_normals, off) / np.maximum(np.linalg.norm(off, axis=1), 1e-300)
    return facing[np.asarray(template.faces)].mean(axis=1) > 0


def links(m: Measurement) -> list[tuple[str, str, str]]:
    """The (from, to, bulge) links of a surface path."""
    ends = [*m.landmarks, m.landmarks[0]] if m.closed else list(m.landmarks)
    return [(ends[i], ends[i + 1], m.bulges[i]) for i in range(len(ends) - 1)]


def normal_landmarks(ms: Sequence[Measurement]) -> list[str]:
    """The landmarks of ``ms`` whose surface normal a tape link bulges along, sorted (their rings of
    faces are read, :func:`_ring_normal`)."""
    return sorted({n for m in ms if m.kind == "surface" for a, b, k in links(m) if k == "normal" for n in (a, b)})


def tape_offsets(m: Measurement) -> tuple[float, ...]:
    """The offsets of a tape's planes from its path's plane: ±bridge, or just the path's. A tape
    with a seat reads the path's plane too: outside the seat only the midline band is read, and
    only the middle plane crosses it."""
    if m.seat is not None:
        return (-m.bridge, 0.0, m.bridge)
    return (-m.bridge, m.bridge) if m.bridge else (0.0,)


def tape_faces(m: Measurement, template: Template) -> np.ndarray:
    """(F,) which of the template's faces the ``surface`` tape ``m`` reads: its parts' faces;
    for a tape with a :attr:`~springjax.measure_table.Measurement.seat` ``(l, h)`` only those
    of the seat (centre z < z(l) and y > y(l) + h, behind the landmark and above it) or of the
    midline band (every corner |x| < :data:`MIDLINE_BAND`).

    Example:
        >>> from springjax.measure_table import MEASUREMENTS
        >>> from springjax.template import load_template
        >>> t = load_template()
        >>> crotch = tape_faces(MEASUREMENTS["total_crotch_length"], t)
        >>> back = tape_faces(MEASUREMENTS["back_waist_length"], t)
        >>> bool(crotch.sum() < back.sum()) and not (crotch & ~back).any()  # the torso's faces, fewer
        True
    """
    faces = np.asarray(template.faces)
    sel = np.isin(template.face_parts, [template.part_index(p) for p in m.parts])
    if m.seat is None:
        return sel
    corners = np.asarray(template.vertices, dtype=np.float64)[faces]
    landmark, height = m.seat
    at = np.asarray(template.vertices[template.landmarks[landmark]], dtype=np.float64)
    centre = corners.mean(axis=1)
    seat = (centre[:, 2] < at[2]) & (centre[:, 1] > at[1] + height)
    midline = (np.abs(corners[..., 0]) < MIDLINE_BAND).all(axis=1)
    return sel & (seat | midline)


def link_key(m: Measurement, link: tuple[str, str, str]) -> tuple:
    return (m.parts, *link, m.bridge, m.seat)


def link_rows(m: Measurement, link: tuple[str, str, str]) -> list[tuple]:
    """The keys of the planes a link is read in: its :func:`link_key`, or one per turn of a taut link's fan."""
    key = link_key(m, link)
    if links(m).index(link) not in m.taut:
        return [key]
    return [(*key, "turned", t) for t in TAUT_TURNS]


def row_turn(key: tuple) -> float:
    """The turn (degrees) of a :func:`link_rows` key's plane from its bulge's plane."""
    return float(key[-1]) if len(key) > 2 and key[-2] == "turned" else 0.0


def turned(xp, bulge, start, end, degrees: float):
    """The bulge direction turned by ``degrees`` about the chord c = end − start.

    With ĉ = c/|c|, g the unit part of ``bulge`` across the chord, g = (b − ĉ⟨ĉ, b⟩)/‖·‖, and
    h = ĉ × g, the plane that holds the chord and cos θ·g + sin θ·h is the bulge's plane turned
    by θ about the chord. θ = 0 returns ``bulge`` itself.
    """
    if degrees == 0.0:
        return bulge
    c = end - start
    c = c / xp.linalg.norm(c)
    g = bulge - c * xp.sum(c * bulge)
    g = g / xp.linalg.norm(g)
    theta = np.radians(degrees)
    return float(np.cos(theta)) * g + float(np.sin(theta)) * xp.cross(c, g)


def link_ends(xp, link, pos: dict, normal_of: Callable, rows) -> list[tuple[Any, Any, Any]]:
    """(start, end, bulge) of each plane a link is read in, one per key of ``rows`` (from
    :func:`link_rows`): its ends, and its bulge (:func:`_bulge`) :func:`turned` by the row's turn."""
    a, b = pos[link[0]], pos[link[1]]
    bulge = _bulge(xp, link, pos, normal_of)
    return [(a, b, turned(xp, bulge, a, b, row_turn(k))) for k in rows]


def shortest(xp, arcs):
    """A taut link's arc: the fan's least arc refined by parabolas, blended where two turns nearly tie.

    Each inner turn j of the fan's arcs f_k (equal turns apart) has the parabola through its arc
    and its neighbours', P_j(t) = f_j + t (f_{j+1} − f_{j−1})/2 + t² (f_{j+1} + f_{j−1} − 2 f_j)/2,
    and its least value over the half step on either side, V_j = min_{|t| ≤ ½} P_j(t); at the
    fan's ends V_k = f_k. The arc is

        L = Σ_k w_k V_k / Σ_k w_k,    w_k = max(0, 1 − (f_k − min f)/δ),    δ = :data:`TAUT_BLEND`,

    arcs and δ in metres.

    Where the least arc f_i is more than δ below every other, this is V_i: the vertex of the
    parabola through the least and its two neighbours, f_i − (f_{i+1} − f_{i−1})² / (8 (f_{i+1} +
    f_{i−1} − 2 f_i)) (the vertex lies within half a step of turn i), or at the fan's end the
    least arc itself. Taking V_i alone jumped where the least arc moved from one turn to the next
    (the two parabolas' vertices differ there by (f_{i+2} − f_{i−1})/8: 0.27 mm on a
    cervicale-to-wrist tape between two population bodies), which a fit can stall on; the
    weights hand L from one V to the other continuously while the two arcs are within δ. A tape
    pulled taut over a convex stretch of skin slides to its shortest path: the arc of the plane
    nearest to it. A NaN arc (a plane that crossed more edges than its slots) gives NaN. One arc
    is returned as it is.
    """
    if len(arcs) == 1:
        return arcs[0]
    f = xp.stack(arcs)
    values = [f[:1]]
    if len(arcs) > 2:
        lo, mid, hi = f[:-2], f[1:-1], f[2:]
        slope, curve = 0.5 * (hi - lo), hi + lo - 2.0 * mid
        convex = curve > 0
        t = xp.clip(-slope / xp.where(convex, curve, 1.0), -0.5, 0.5)

        def at(t):
            return mid + t * slope + 0.5 * curve * t * t

        values.append(xp.where(convex, at(t), xp.minimum(at(-0.5), at(0.5))))
    values.append(f[-1:])
    weight = xp.maximum(0.0, 1.0 - (f - xp.min(f)) / TAUT_BLEND)
    return xp.sum(weight * xp.concatenate(values)) / xp.sum(weight)


def planes(lm: list, m: Measurement, xp) -> list[tuple]:
    """(origin, normal, in-plane reference) of each plane of a section measurement.

    ``lm`` holds the positions of ``m.landmarks``; ``xp`` is ``numpy`` or ``jax.numpy``.
    """
    if m.plane is None:
        raise ValueError(f"{m.name} is not a section measurement: it has no plane")
    mode, frac = m.plane
    fracs = [frac] if m.sweep is None else [float(x) for x in np.linspace(*m.sweep)]  # weak-typed scalars
    dtype = lm[0].dtype
    out = []
    for fr in fracs:
        if mode == "horizontal":
            y = _level(lm, fr) + PLANE_OFFSET
            # Perimeter, breadth and depth do not depend on where in the plane the origin is.
            origin = xp.zeros(3, dtype=dtype).at[1].set(y) if xp is jnp else np.array([0.0, y, 0.0])
            out.append((origin, xp.array([0.0, 1.0, 0.0], dtype=dtype), xp.array([1.0, 0.0, 0.0], dtype=dtype)))
        elif mode == "front_back":
            # Through the front and back points, level across: the neck's axis leans ~20°
            # forward, and a horizontal plane half-way up the front of the neck ran below the
            # cervicale on 89% of 300 population bodies, through the trapezius on 12% (a
            # 48-57 cm "neck"); this plane is within 4.5° of normal to the neck's axis on average.
            front, back = _front_back(lm, fr)
            across = xp.array([1.0, 0.0, 0.0], dtype=dtype)
            out.append((front, xp.cross(back - front, across), across))
        else:
            axis = lm[1] - lm[0]
            # e₁ across the limb, in the plane spanned by the limb axis and the vertical.
            out.append((lm[0] + fr * axis, axis, xp.cross(axis, xp.array([0.0, 0.0, 1.0], dtype=dtype))))
    return out


def _front_back(lm, frac):
    """The front point l₀ + frac·(l₁ − l₀) and the back point l₂ + frac·(l₃ − l₂) of a front-back plane."""
    return lm[0] + frac * (lm[1] - lm[0]), lm[2] + frac * (lm[3] - lm[2])


def _level(lm, frac):
    """y(l₀) + frac·(y(l₁) − y(l₀)), or y(l₀) with one landmark or frac 0."""
    return lm[0][1] if len(lm) == 1 or frac == 0 else lm[0][1] + frac * (lm[1][1] - lm[0][1])


def _bulge(xp, link, pos: dict, normal_of: Callable):
    """The direction a tape link bulges to (see the module docstring)."""
    a, b, kind = link
    if BULGES[kind] is not None:
        return xp.asarray(BULGES[kind], dtype=pos[a].dtype)
    na, nb = normal_of(a), normal_of(b)  # "normal"
    return na / xp.linalg.norm(na) + nb / xp.linalg.norm(nb)


def _ring_normal(xp, v, ring: np.ndarray):
    """Area-weighted normal Σ (b − a) × (c − a) of the faces ``ring`` (k, 3) round a vertex."""
    a, b, c = v[ring[:, 0]], v[ring[:, 1]], v[ring[:, 2]]
    return xp.sum(xp.cross(b - a, c - a), axis=0)


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """Index arrays of every measurement on one template (built once), or on a vertex subset.

    Attributes:
        landmark_index: landmark → vertex (in the indexed vertices).
        section_verts: per :func:`section_key`, the vertices of the candidate edges of its planes;
            section_edges: those edges, as indices into ``section_verts`` (a section reads
            ``vertices[section_verts]`` only).
        link_verts, link_edges: the same per plane of a tape link (:func:`link_rows`).
        ring_faces: landmark → the (k, 3) faces round it (for links that bulge along normals).
        faces: the faces (for the volume); empty where the subset lacks them. Faces 2q and
            2q + 1 that split one quad (a, b, c, d) as (a, b, c), (a, c, d) are kept as that
            quad in ``volume_quads``, the rest in ``volume_faces``.
        floor_index: vertices that can be lowest; ``None``: all of them.
        slots: per section and tape link, the crossing slots of the fast path: twice the most
            edges one of its planes crosses on the template, rounded up to 16 (at least 32):
            over 1,000 bodies 4 sd from the population mean no plane crossed more.
        wide_slots: the crossings the wide path holds (at most
            :data:`~springjax.sections.MAX_CROSSINGS`; 256 in the plans of fits).
        mode: ``"fast"``: :attr:`slots` crossings at most, a plane that crosses more makes the
            measurement NaN (:class:`~springjax.measurements.Measurer` then takes those bodies
            again in the ``"wide"`` mode); ``"wide"``: up to
            :data:`~springjax.sections.MAX_CROSSINGS`; ``"both"``: the fast path where every
            plane fits it, else the wide one (a ``lax.cond``; under ``vmap`` one decision for the
            batch: the wide one for every body where any body needs it).
        section_neighbours: per section, :func:`~springjax.sections.edge_neighbours` of its
            candidates where only the longest piece counts.
    """

    landmark_index: dict[str, int]
    section_verts: dict[tuple, np.ndarray]
    section_edges: dict[tuple, np.ndarray]
    link_verts: dict[tuple, np.ndarray]
    link_edges: dict[tuple, np.ndarray]
    ring_faces: dict[str, np.ndarray]
    faces: np.ndarray
    volume_quads: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4), np.int32))
    volume_faces: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3), np.int32))
    floor_index: np.ndarray | None = None
    slots: dict[tuple, int] = dataclasses.field(default_factory=dict)
    mode: str = "fast"
    wide_slots: int = MAX_CROSSINGS
    section_neighbours: dict[tuple, np.ndarray | None] = dataclasses.field(default_factory=dict)

    @classmethod
    def build(cls, template: Template) -> "Plan":
        """The plan of every measurement of :data:`~springjax.measure_table.MEASUREMENTS` on ``template``."""
        v = np.asarray(template.vertices, dtype=np.float64)
        edges: dict[tuple, np.ndarray] = {}
        link_edges: dict[tuple, np.ndarray] = {}
        rings: dict[str, np.ndarray] = {}
        slots: dict[tuple, int] = {}
        neighbours: dict[tuple, np.ndarray | None] = {}
        faces = np.asarray(template.faces)
        for m in MEASUREMENTS.values():
            if m.section_like and section_key(m) not in edges:
                key = section_key(m)
                f = faces[section_faces(m, template)]
                e = mesh.edges(f)
                keep = np.zeros(len(e), dtype=bool)
                most = 0
                for origin, normal, _ in planes([v[template.landmarks[n]] for n in m.landmarks], m, np):
                    da, db = _distances(v, e, origin, normal)
                    keep |= (np.minimum(np.abs(da), np.abs(db)) < m.band) | ((da > 0) != (db > 0))
                    most = max(most, int(((da > 0) != (db > 0)).sum()))
                edges[key] = e[keep].astype(np.int32)
                slots[key] = _capacity(most, len(edges[key]))
                neighbours[key] = edge_neighbours(edges[key], f) if m.pieces == "largest" else None
            if m.kind == "surface":
                f = faces[tape_faces(m, template)]
                pos = {n: v[template.landmarks[n]] for n in m.landmarks}
                for n in m.landmarks:
                    rings.setdefault(n, _faces_round(faces, template.landmarks[n]))
                for link in links(m):
                    rows = [k for k in link_rows(m, link) if k not in link_edges]
                    ends = link_ends(np, link, pos, lambda n: _ring_normal(np, v, rings[n]), rows)
                    for key, (a, b, bulge) in zip(rows, ends, strict=True):
                        link_edges[key], most = _link_candidates(v, mesh.edges(f), a, b, bulge, tape_offsets(m))
                        slots[key] = _capacity(most, len(link_edges[key]))
        section_verts, edges = _localise(edges)
        link_verts, link_edges = _localise(link_edges)
        return cls(
            dict(template.landmarks),
            section_verts,
            edges,
            link_verts,
            link_edges,
            rings,
            faces,
            slots=slots,
            section_neighbours=neighbours,
        )

    def __post_init__(self):
        if len(self.faces) and not len(self.volume_quads) and not len(self.volume_faces):
            quads, rest = _quads_of(np.asarray(self.faces))
            object.__setattr__(self, "volume_quads", quads)
            object.__setattr__(self, "volume_faces", rest)

    def with_mode(self, mode: str) -> "Plan":
        """This plan with another crossing-slot :attr:`mode`."""
        return dataclasses.replace(self, mode=validate.choice(mode, "mode", ("fast", "wide", "both")))

    def crossing_slots(self, key: tuple) -> tuple[int | None, int]:
        """(slots tried first or ``None``, the most slots) of a section or link in this mode."""
        if self.mode == "fast":
            return None, self.slots[key]
        wide = min(self.wide_slots, MAX_CROSSINGS)
        if self.mode == "wide":
            return None, wide
        return self.slots[key], wide


def _quads_of(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive triangle pairs (a, b, c), (a, c, d) as quads (a, b, c, d), and the other faces."""
    n = len(faces) // 2 * 2
    first, second = faces[0:n:2], faces[1:n:2]
    pair = (first[:, 0] == second[:, 0]) & (first[:, 2] == second[:, 1])
    quads = np.concatenate([first[pair], second[pair][:, 2:]], axis=1).astype(np.int32)
    rest = np.concatenate([first[~pair], second[~pair], faces[n:]]).astype(np.int32)
    return quads, rest


def _localise(edges: dict[tuple, np.ndarray]) -> tuple[dict, dict]:
    """Per key, the edges' vertices and the edges as indices into them."""
    verts, local = {}, {}
    for key, e in edges.items():
        verts[key], inverse = np.unique(e, return_inverse=True)
        verts[key] = verts[key].astype(np.int32)
        local[key] = inverse.reshape(e.shape).astype(np.int32)
    return verts, local


def _capacity(most: int, n_edges: int) -> int:
    return int(min(max(32, -(-2 * most // 16) * 16), max(n_edges, 1)))


def _distances(v, e, origin, normal):
    d = (v - origin) @ (normal / np.linalg.norm(normal))
    return d[e[:, 0]], d[e[:, 1]]


def _faces_round(faces: np.ndarray, vertex: int) -> np.ndarray:
    return faces[(faces == vertex).any(axis=1)].astype(np.int32)


def _link_candidates(v, e, a, b, bulge, offsets) -> tuple[np.ndarray, int]:
    """Edges within :data:`SECTION_BAND` of a link's plane and :data:`LINK_MARGIN` of its strip,
    and the most of them one of its planes crosses on the template."""
    chord = b - a
    length = np.linalg.norm(chord)
    e1 = chord / length
    n = np.cross(chord, bulge)
    n /= np.linalg.norm(n)
    e2 = np.cross(n, e1)
    da, db = _distances(v, e, a, n)
    near = (np.minimum(np.abs(da), np.abs(db)) < SECTION_BAND) | ((da > 0) != (db > 0))
    q1 = (v - a) @ e1
    q2 = (v - a) @ e2
    lo, hi = np.minimum(q1[e[:, 0]], q1[e[:, 1]]), np.maximum(q1[e[:, 0]], q1[e[:, 1]])
    in_strip = (hi > -LINK_MARGIN) & (lo < length + LINK_MARGIN)
    outside = np.maximum(q2[e[:, 0]], q2[e[:, 1]]) > -LINK_MARGIN
    chosen = e[near & in_strip & outside]
    most = 0
    for s in offsets:
        da, db = _distances(v, chosen, a + s * n, n)
        most = max(most, int(((da > 0) != (db > 0)).sum()))
    return chosen.astype(np.int32), most


def restricted_plan(names: Sequence[str], plan: Plan, n_vertices: int, floor_vertices: np.ndarray):
    """The vertices a set of measurements reads, and the plan re-indexed onto just those.

    Returns ``(index, plan)``: sorted vertex indices (all of them if ``weight`` is asked) and a
    :class:`Plan` whose indices point into ``vertices[index]``.
    """
    ms = [MEASUREMENTS[n] for n in resolve_names(list(names))]
    floor_vertices = np.asarray(floor_vertices, dtype=np.int64)
    section_keys = [section_key(m) for m in ms if m.section_like]
    link_keys = [r for m in ms if m.kind == "surface" for k in links(m) for r in link_rows(m, k)]
    normals = normal_landmarks(ms)
    if any(m.kind == "weight" for m in ms):
        index = np.arange(n_vertices)
    else:
        # Only a height above the floor, or a path down to it, reads the floor vertices.
        from_floor = [(m.kind == "height" and (len(m.landmarks) == 1 or m.plane is not None)) or m.to_floor for m in ms]
        need = [floor_vertices] if any(from_floor) else []
        need += [np.asarray([plan.landmark_index[n] for n in m.landmarks], dtype=np.int64) for m in ms]
        need += [plan.section_verts[k].astype(np.int64) for k in section_keys]
        need += [plan.link_verts[k].astype(np.int64) for k in link_keys]
        need += [plan.ring_faces[n].ravel().astype(np.int64) for n in normals]
        index = np.unique(np.concatenate(need)) if need else np.zeros(0, np.int64)
    position = np.full(n_vertices, -1, dtype=np.int64)
    position[index] = np.arange(len(index))
    sub = Plan(
        landmark_index={n: int(position[i]) for n, i in plan.landmark_index.items() if position[i] >= 0},
        section_verts={k: position[plan.section_verts[k]].astype(np.int32) for k in section_keys},
        section_edges={k: plan.section_edges[k] for k in section_keys},
        link_verts={k: position[plan.link_verts[k]].astype(np.int32) for k in link_keys},
        link_edges={k: plan.link_edges[k] for k in link_keys},
        ring_faces={n: position[plan.ring_faces[n]].astype(np.int32) for n in normals},
        faces=position[plan.faces] if len(index) == n_vertices else np.zeros((0, 3), np.int64),
        floor_index=position[floor_vertices] if np.all(position[floor_vertices] >= 0) else None,
        slots=plan.slots,
        mode="both",
        # A fit on an accelerator runs people side by side (vmap), where one person who needs the
        # wide path takes the whole batch there: it holds 256 crossings (what every plane of a
        # plausible body needs several times over), not 1,024.
        wide_slots=RESTRICTED_WIDE_SLOTS,
        section_neighbours=plan.section_neighbours,
    )
    return index, sub
