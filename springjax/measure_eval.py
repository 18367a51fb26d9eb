"""One body's measurements from a :class:`~springjax.measure_plan.Plan`, alike sections side by side.

The evaluator computes what :mod:`springjax.measure_plan`'s docstring defines (heights,
lengths, tapes along the skin, girths, breadths, depths, weight). Its sections and tape links
are not computed one by one: rows of similar size (candidate edges E, crossing slots S) form a
*class*, whose index arrays are padded to the class's largest row and evaluated as one
``vmap``-ed computation. A padded edge joins vertex 0 to itself, so it never crosses a plane
and a row's result is what it would be alone. XLA then compiles and runs a few wide
operations per class instead of the same few dozen small ones per section, which is most of a
section's cost on a CPU and of the program's compile time.

Rows are merged into classes greedily while merging lowers the estimated cost
G·(E + :data:`SLOT_COST`·S) + :data:`CLASS_COST` of the classes (G rows, E and S the class's
largest): a crossing slot costs the hull walk's 2 × 64 direction tests, a class the fixed cost
of its operations. Classes are formed per kind (final sections; sections with their longest
piece; the planes an extremum girth picks from; tape links by their number of parallel
planes). In the ``"both"`` mode one ``lax.cond`` per class tries the fast slot count.
"""

import dataclasses
from collections.abc import Callable, Hashable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .measure_plan import (
    Plan,
    _level,
    _ring_normal,
    link_ends,
    link_rows,
    links,
    normal_landmarks,
    planes,
    section_key,
    shortest,
    tape_offsets,
)
from .measure_table import MEASUREMENTS, Measurement
from .sections import (
    N_DIRECTIONS,
    _arc,
    _crossings,
    _extents,
    _fewer_slots_first,
    arc_planes,
    overflow_nan,
)

__all__ = ["CLASS_COST", "SLOT_COST", "evaluator"]

SLOT_COST = 16  # a crossing slot, in candidate-edge equivalents (the hull walk's 2 × 64 directions)
CLASS_COST = 2000  # a class's own fixed cost, in the same units


@dataclasses.dataclass(frozen=True)
class _Class:
    """Rows evaluated together: their keys, and their index arrays padded to the largest row."""

    rows: tuple
    verts: np.ndarray  # (G, V) vertex indices into the body
    edges: np.ndarray | jax.Array  # (G, E, 2) edges, as indices into that row's ``verts`` (traced in a fit's loops)
    neighbours: np.ndarray | jax.Array | None  # (G, E, 4) or None
    first: int | None  # crossing slots tried first ("both" mode), else None
    most: int  # the most crossing slots


def _partition(
    sizes: Sequence[tuple[int, int]], tags: Sequence[Hashable], class_cost: int | None = None
) -> list[list[int]]:
    """Rows → classes: merge the pair that lowers the estimated cost most, while one does.

    ``class_cost`` is a class's fixed cost (default :data:`CLASS_COST`, read when called).
    """
    class_cost = CLASS_COST if class_cost is None else class_cost
    groups = [[i] for i in range(len(sizes))]

    def cost(g):
        e = max(sizes[i][0] for i in g)
        s = max(sizes[i][1] for i in g)
        return len(g) * (e + SLOT_COST * s) + class_cost

    while True:
        best = None
        for a in range(len(groups)):
            for b in range(a + 1, len(groups)):
                if tags[groups[a][0]] != tags[groups[b][0]]:
                    continue
                gain = cost(groups[a]) + cost(groups[b]) - cost(groups[a] + groups[b])
                if gain > 0 and (best is None or gain > best[0]):
                    best = (gain, a, b)
        if best is None:
            return [sorted(g) for g in groups]
        _, a, b = best
        groups[a] = groups[a] + groups[b]
        del groups[b]


def _pad(arrays: list[np.ndarray], fill: int) -> np.ndarray:
    n = max(len(a) for a in arrays)
    return np.stack([np.concatenate([a, np.full((n - len(a), *a.shape[1:]), fill, a.dtype)]) for a in arrays])


def _classes(rows: list, key_of: Callable, verts: dict, edges: dict, tag_of: Callable, c: Plan, nbrs=None):
    """The classes of ``rows`` (each row reads the arrays of ``key_of(row)``)."""
    keys = [key_of(r) for r in rows]
    sizes = [(len(edges[k]), c.slots[k]) for k in keys]
    out = []
    for g in _partition(sizes, [tag_of(r) for r in rows]):
        ks = [keys[i] for i in g]
        slots = [c.crossing_slots(k) for k in ks]
        firsts = [s[0] for s in slots if s[0] is not None]
        out.append(
            _Class(
                rows=tuple(rows[i] for i in g),
                verts=_pad([verts[k] for k in ks], 0),
                edges=_pad([edges[k] for k in ks], 0),
                neighbours=None if nbrs is None or nbrs[ks[0]] is None else _pad([nbrs[k] for k in ks], -1),
                first=max(firsts) if firsts else None,
                most=max(s[1] for s in slots),
            )
        )
    return out


def _stack(rows: list[tuple]) -> tuple:
    return tuple(jnp.stack([r[i] for r in rows]) for i in range(len(rows[0])))


def _section_class(k: _Class, v, placed: list[tuple], pick: bool = False):
    """Each row's (perimeter, breadth, depth), or with ``pick`` its perimeter alone; and its crossings."""
    origin, normal, reference = _stack(placed)
    sub = v[k.verts]
    crossing = jax.vmap(_crossings)(sub, k.edges, origin, normal)
    counts = crossing[-1]

    def at(slots):
        if pick:

            def one(s, e, cr, o, n, r, nb):
                return (_extents(s, e, cr, o, n, r, N_DIRECTIONS, slots, nb)[0],)

        else:

            def one(s, e, cr, o, n, r, nb):
                return _extents(s, e, cr, o, n, r, N_DIRECTIONS, slots, nb)

        nbrs = None if k.neighbours is None else jnp.asarray(k.neighbours)
        return jax.vmap(one)(sub, jnp.asarray(k.edges), crossing, origin, normal, reference, nbrs)

    out = _fewer_slots_first(at, counts, k.first, k.most, k.edges.shape[1])
    return overflow_nan(out, counts, k.most), counts


def _link_class(k: _Class, v, ends: list[tuple], offsets: tuple[float, ...]):
    """Each row's tape-link arc (:func:`~springjax.sections.hull_arc`)."""
    start, end, bulge = _stack(ends)
    sub = v[k.verts]
    placed = jax.vmap(lambda s, e, a, b, g: arc_planes(s, e, a, b, g, offsets))(sub, k.edges, start, end, bulge)
    counts = placed[-1]

    def at(slots):
        def one(s, e, a, b, g, p):
            return _arc(s, e, a, b, g, offsets, p, N_DIRECTIONS, slots)

        return (jax.vmap(one)(sub, jnp.asarray(k.edges), start, end, bulge, placed),)

    out = _fewer_slots_first(at, counts, k.first, k.most, k.edges.shape[1])
    return overflow_nan(out, jnp.max(counts, axis=1), k.most)[0]


def evaluator(names: Sequence[str], c: Plan) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """``one(v, density)`` → (len(names),) measurements of one body, on the vertices ``c`` indexes.

    The classes are formed here, once; ``one`` is traced by its caller (``jit``, ``vmap``,
    ``grad``).
    """
    ms = [MEASUREMENTS[n] for n in names]
    by_section: dict[tuple, Measurement] = {}
    by_link: dict[tuple, tuple[Measurement, tuple]] = {}
    for m in ms:
        if m.section_like:
            by_section.setdefault(section_key(m), m)
        if m.kind == "surface":
            for link in links(m):
                for key in link_rows(m, link):
                    by_link.setdefault(key, (m, link))
    sweeps = [k for k, m in by_section.items() if m.sweep is not None]
    n_planes = {k: len(np.linspace(*by_section[k].sweep)) for k in sweeps}  # type: ignore[misc]
    picks = _classes(
        [(k, i) for k in sweeps for i in range(n_planes[k])],
        lambda r: r[0],
        c.section_verts,
        c.section_edges,
        lambda r: c.section_neighbours[r[0]] is not None,
        c,
        c.section_neighbours,
    )
    finals = _classes(
        list(by_section),
        lambda k: k,
        c.section_verts,
        c.section_edges,
        lambda k: c.section_neighbours[k] is not None,
        c,
        c.section_neighbours,
    )
    link_classes = _classes(
        list(by_link), lambda k: k, c.link_verts, c.link_edges, lambda k: tape_offsets(by_link[k][0]), c
    )

    # The landmarks are read in one gather: under reverse mode each read of the body turns into a
    # scatter-add into zeros the size of the body, and reading each landmark where it was used
    # (147 reads for the heights, lengths and tapes) made the heights' and lengths' gradient
    # several times what it is with one. The faces round a vertex whose normal a tape's bulge
    # follows are one gather each, not one per corner.
    lm_names = sorted({n for m in ms for n in m.landmarks})
    lm_index = np.asarray([c.landmark_index[n] for n in lm_names], np.int32)
    ring_corners = {n: np.arange(3 * len(c.ring_faces[n])).reshape(-1, 3) for n in normal_landmarks(ms)}

    def one(v, density):
        at = dict(zip(lm_names, v[lm_index], strict=True))
        floor = jnp.min(v[:, 1] if c.floor_index is None else v[c.floor_index, 1])

        def normal_of(n):
            return _ring_normal(jnp, v[c.ring_faces[n].reshape(-1)], ring_corners[n])

        placed = {k: planes([at[n] for n in m.landmarks], m, jnp) for k, m in by_section.items()}
        # An extremum girth: every plane of its sweep is walked without derivatives, the extreme
        # perimeter picks one, and that plane is sectioned again with them (below), which gives
        # the same perimeter: the girth is the extreme of its planes' perimeters, continuous in
        # the body. A plane that overflows the slots wins, so the girth is NaN (and retried wide).
        still_v, still = jax.lax.stop_gradient((v, placed))
        walked: dict[tuple, jax.Array] = {}
        for k in picks:
            (per,), counts = _section_class(k, still_v, [still[key][i] for key, i in k.rows], pick=True)
            for j, row in enumerate(k.rows):
                walked[row] = jnp.where(counts[j] > k.most, jnp.inf, per[j])
        chosen, overflow = {}, {}
        for key in sweeps:
            sign = 1.0 if by_section[key].extremum == "max" else -1.0
            perims = jnp.stack([walked[(key, i)] for i in range(n_planes[key])])
            best = jnp.argmax(jnp.where(jnp.isinf(perims), jnp.inf, sign * perims))
            chosen[key] = tuple(x[best] for x in _stack(placed[key]))
            overflow[key] = jnp.isinf(perims[best])
        sections: dict[tuple, tuple] = {}
        for k in finals:
            rows = [chosen[key] if key in chosen else placed[key][0] for key in k.rows]
            out, _ = _section_class(k, v, rows)
            for j, key in enumerate(k.rows):
                vals = tuple(x[j] for x in out)
                sections[key] = tuple(jnp.where(overflow[key], jnp.nan, x) for x in vals) if key in overflow else vals
        arcs: dict[tuple, jax.Array] = {}
        for k in link_classes:
            ends = []
            for key in k.rows:
                m, link = by_link[key]
                ends += link_ends(jnp, link, {n: at[n] for n in m.landmarks}, normal_of, [key])
            arc = _link_class(k, v, ends, tape_offsets(by_link[k.rows[0]][0]))
            arcs.update({key: arc[j] for j, key in enumerate(k.rows)})
        return jnp.stack([_evaluate_one(v, at, m, c, density, floor, sections, arcs) for m in ms])

    return one


def _evaluate_one(v, at: dict, m: Measurement, c: Plan, density, floor, sections: dict, arcs: dict):
    """Measurement ``m`` of the body ``v``, its landmarks' positions ``at``, from the computed sections and arcs."""
    if m.kind == "weight":
        return density * _six_volume(v, c.volume_quads, c.volume_faces) / 6.0
    if m.section_like:
        per, breadth, depth = sections[section_key(m)]
        return {"circumference": per, "breadth": breadth, "depth": depth}[m.kind]
    pts = [at[n] for n in m.landmarks]
    if m.kind == "surface":
        total = sum(_taut(*[arcs[k] for k in link_rows(m, link)]) for link in links(m))
        return total + (pts[-1][1] - floor if m.to_floor else 0.0)
    if m.kind == "height":
        if m.plane is not None:
            return _level(pts, m.plane[1]) - floor
        return pts[0][1] - floor if len(pts) == 1 else pts[1][1] - pts[0][1]
    if m.horizontal:
        pts = [p * jnp.asarray([1.0, 0.0, 1.0], dtype=p.dtype) for p in pts]
    steps = [jnp.linalg.norm(pts[i + 1] - pts[i]) for i in range(len(pts) - 1)]
    return sum(steps[:-1]) + m.last_fraction * steps[-1]


@jax.custom_jvp
def _taut(*arcs):
    """A link's arc from its fan's arcs: :func:`~springjax.measure_plan.shortest`, whose
    derivative is zero where an arc is NaN (its plane crossed more edges than its slots).

    The blend's weights are read from the arcs, so a NaN arc makes its partials NaN, and a
    reverse pass multiplies them by the cotangent even where that is zero (0 × NaN): every
    measurement's gradient that shares a vertex with the fan turned NaN, not only this
    measurement's. Where every arc is defined value and derivative are the blend's; where one
    is NaN the value is NaN and the derivative zero, taken at the arcs with the NaN ones set to 0
    so that no partial is NaN.
    """
    return shortest(jnp, list(arcs))


@_taut.defjvp
def _taut_tangent(primals, tangents):
    undefined = jnp.any(jnp.isnan(jnp.stack(primals)))
    finite = [jnp.where(jnp.isnan(a), 0.0, a) for a in primals]
    value, tangent = jax.jvp(lambda *a: shortest(jnp, list(a)), tuple(finite), tuple(tangents))
    # Where every arc is defined, ``finite`` is ``primals``: one blend gives the value too.
    return jnp.where(undefined, jnp.nan, value), jnp.where(undefined, 0.0, tangent)


def _six_volume(v, quads: np.ndarray, faces: np.ndarray):
    """6V = Σ_quads a·((b − d) × c) + Σ_triangles a·(b × c), outward faces.

    A quad (a, b, c, d) is the triangles (a, b, c) and (a, c, d): a·(b × c) + a·(c × d) =
    a·((b − d) × c), three products per quad. The corners are gathered from the coordinate rows
    xᵀ (3, V), not from the (V, 3) points: under ``vmap`` XLA transposed gathered (B, Q, 3)
    points before their sum, extra passes over the whole mesh that gathered rows do not need.
    """
    x = v.T
    six_v = _triple_dot(x[:, quads[:, 0]], x[:, quads[:, 1]] - x[:, quads[:, 3]], x[:, quads[:, 2]])
    if len(faces):
        six_v = six_v + _triple_dot(x[:, faces[:, 0]], x[:, faces[:, 1]], x[:, faces[:, 2]])
    return six_v


def _triple_dot(a, b, c):
    """Σ_i a_i·(b_i × c_i) over the columns of three (3, N) coordinate arrays."""
    cross = jnp.stack([b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0]])
    return jnp.sum(a * cross)
