"""Plane sections of a triangle mesh and their convex hulls, in pure JAX (no template knowledge).

What a tape reads, as geometry: the crossings of a plane with a set of edges, the convex hull
of those points in the plane, its perimeter (a girth), extents (a breadth, a depth) and, for a
tape laid between two points over the surface, the hull's arc on one side of their chord.
:mod:`springjax.measure_plan` places the planes on a body; :mod:`springjax.measure_table`
says which measurement uses which.

A section's points are the crossings of the plane with the candidate edges,
x_e = a + t (b − a), t = d_a / (d_a − d_b), where d = (x − p₀)·n is the signed distance to the
plane; only edges whose ends lie on opposite sides count (an end on the plane counts). The
hull's vertices are found as the points of largest ⟨x_e − p₀, u_k⟩ for K directions
u_k = cos θ_k e₁ + sin θ_k e₂ at half steps; as u_k turns they follow the hull in order, and
the perimeter is the length of that closed chain,

    P = Σ_k ‖x_{i(k+1)} − x_{i(k)}‖,    i(k) = argmax_e ⟨x_e − p₀, u_k⟩,

with K = 64: a hull vertex whose exterior angle is under 5.6° can be stepped over, which
shortens P by a fraction of a millimetre (``benchmarks/measurements.py`` compares every girth
with an exact hull). Gradients flow through the crossing points that span the hull: a custom
JVP differentiates P as a function of the few crossing edges the walk found (their ends'
positions and the plane), so a reverse pass reads those edges' vertices, not every candidate.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["MAX_CROSSINGS", "N_DIRECTIONS", "edge_neighbours", "hull_arc", "section_extents"]

N_DIRECTIONS = 64  # the hull walk's directions
MAX_CROSSINGS = 1024  # the most crossing edges a section handles (the wide path)
# A tape passes over a point δ past one of its ends at that end, lowered by END_STEEPNESS·δ
# (_between_ends): skin within atan(1/4) = 14° of upright there counts; the cut at the ends made
# continuous. Against the cut, over 40 population bodies, it moved each tape by 2.5 mm or less on
# average, 10 mm at most (a neck base); a 45° wedge (1) moved them by up to 8 mm on average and
# 28 mm at most, and climbed the neck behind the side neck point on the shoulder's tape.
END_STEEPNESS = 4.0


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
        n_directions: K, the directions that find the hull's vertices (see ``_chain_extents``).
        max_crossings: the most crossing edges handled; more give NaN.
        expected_crossings: if given, a smaller number of crossing slots tried first (the
            cost is K × slots); a section with more crossings falls back to ``max_crossings``
            (under ``vmap``, for the whole batch where any body's does). The result is the same
            either way.
        neighbours: if given (:func:`edge_neighbours` of ``edges`` and the faces they come
            from), only the longest connected piece of the section counts; otherwise all of it.

    Returns:
        ``(perimeter, breadth, depth)`` of the convex hull of the crossing points (metres).
        With fewer than two crossings the result is 0; with more than ``max_crossings``
        crossing edges it is NaN (see the comment in the code).
    """
    nb = None if neighbours is None else jnp.asarray(neighbours)
    return _section_extents(
        vertices, jnp.asarray(edges), origin, normal, reference, nb, n_directions, max_crossings, expected_crossings
    )


@functools.partial(jax.jit, static_argnums=(6, 7, 8))
def _section_extents(
    vertices, edges, origin, normal, reference, neighbours, n_directions, max_crossings, expected_crossings
):
    """:func:`section_extents`, compiled as one program (called outside a trace it would run
    op by op, compiling each operation for each new shape)."""
    crossing = _crossings(vertices, edges, origin, normal)
    n_cross = crossing[-1]

    def extents(slots):
        return _extents(vertices, edges, crossing, origin, normal, reference, n_directions, slots, neighbours)

    out = _fewer_slots_first(extents, n_cross, expected_crossings, max_crossings, len(edges))
    return overflow_nan(out, n_cross, max_crossings)


def overflow_nan(values, counts, max_crossings):
    """``values`` (a tuple of arrays), NaN where ``counts > max_crossings``.

    More crossings than slots would lose hull points, so the result turns NaN instead of
    reading short.
    """
    nan = jnp.asarray(jnp.nan, dtype=values[0].dtype)
    return tuple(jnp.where(counts > max_crossings, nan, x) for x in values)


def _extents(vertices, edges, crossing, origin, normal, reference, n_directions, slots, neighbours=None):
    """(perimeter, breadth, depth) of the section in ``slots`` crossing slots (no overflow test).

    The values come from walking the crossing points' hull; the derivatives (a custom JVP,
    :func:`_extents_tangent`) from :func:`_chain_extents` of the crossing edges the walk found
    (:func:`_section_chain`), which reads only those edges' ends: a reverse pass then touches
    2·(K + 8) vertices instead of every candidate edge, crossing slot and vertex."""
    nb = None if neighbours is None else jnp.asarray(neighbours)
    return _walked_extents(vertices, jnp.asarray(edges), crossing, origin, normal, reference, nb, n_directions, slots)


@functools.partial(jax.custom_jvp, nondiff_argnums=(7, 8))
def _walked_extents(vertices, edges, crossing, origin, normal, reference, neighbours, n_directions, slots):
    q, crosses, valid, _ = _section_points(vertices, edges, crossing, origin, normal, reference, slots, neighbours)
    chain = _hull_chain(q, crosses, _directions(n_directions, q.dtype))
    perimeter = jnp.where(valid, _chain_length(jnp.concatenate([chain, chain[:1]])), 0.0)
    axes = jnp.where(valid, jnp.max(_projections(q, crosses, jnp.asarray(_AXES, q.dtype)), axis=1), 0.0)
    return perimeter, axes[0] + axes[2], axes[1] + axes[3]


@_walked_extents.defjvp
def _extents_tangent(n_directions, slots, primals, tangents):
    """The JVP of :func:`_walked_extents`: that of :func:`_chain_extents` on the edges
    :func:`_section_chain` picks (the same values, and the exact derivative wherever the hull's
    vertex set is locally fixed). ``crossing``'s tangents are not read: the chain recomputes the
    crossings from the body and the plane."""
    vertices, edges, crossing, origin, normal, reference, neighbours = primals
    dv, _, _, d_origin, d_normal, d_reference, _ = tangents
    index, valid = _section_chain(vertices, edges, crossing, origin, normal, reference, n_directions, slots, neighbours)
    ends = jnp.asarray(edges)[index]

    def chain(v, o, n, r):
        return _chain_extents(v[ends[:, 0]], v[ends[:, 1]], o, n, r, valid, n_directions)

    return jax.jvp(chain, (vertices, origin, normal, reference), (dv, d_origin, d_normal, d_reference))


# The support function's 4 axis directions in the plane: +e₁, +e₂, −e₁, −e₂.
_AXES = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))


def _section_chain(vertices, edges, crossing, origin, normal, reference, n_directions, slots, neighbours=None):
    """Which crossing edges a section's measures read: ``(index, valid)``.

    ``index`` (K + 8,) holds candidate edges: the hull vertex of each of the K directions, in
    order (:func:`_hull_index`), then for each axis direction of :data:`_AXES` the two crossings
    of largest projection (mirrored points tie there, and the derivative of the support
    function is then their average, what a central difference measures). ``valid``: at least
    two crossings. No derivative: the measures are :func:`_chain_extents` of these edges, whose
    derivative is the exact one wherever the hull's vertex set is locally fixed.
    """
    v, cr, o, nrm, ref = jax.lax.stop_gradient((vertices, crossing, origin, normal, reference))
    q, crosses, valid, keep = _section_points(v, edges, cr, o, nrm, ref, slots, neighbours)
    i = _hull_index(q, crosses, _directions(n_directions, q.dtype))
    p = _projections(q, crosses, jnp.asarray(_AXES, q.dtype))  # (4, S)
    first = jnp.argmax(p, axis=1).astype(jnp.int32)
    taken = jnp.arange(p.shape[1], dtype=jnp.int32) == first[:, None]
    second = jnp.argmax(jnp.where(taken, -jnp.inf, p), axis=1).astype(jnp.int32)
    return keep[jnp.concatenate([i, jnp.stack([first, second], axis=1).reshape(-1)])], valid


def _chain_extents(a, b, origin, normal, reference, valid, n_directions=N_DIRECTIONS):
    """(perimeter, breadth, depth) of a section from the crossing edges (a, b) that
    :func:`_section_chain` picked: the first K its hull's vertices in order, the last 8 the
    axis directions' candidates.

    The perimeter is the length of the closed chain of hull vertices,
    P = Σ_k ‖x_{i(k+1)} − x_{i(k)}‖ (repeats add 0). A hull vertex whose exterior angle α is
    under the step 2π/K can be stepped over; the chord then replaces two edges of lengths a, b,
    shorter by about ab·α²/(2(a + b)): 0.02 mm for 1-cm edges at K = 64. Breadth and depth
    are the support function h(u) = max ⟨x − p₀, u⟩ in the axis directions, h(e₁) + h(−e₁) and
    h(e₂) + h(−e₂). (Cauchy's formula P = ∫ h(θ) dθ with the same K samples errs by O(P/K²)
    and needed four times the directions for the same accuracy.) With the edges fixed this is
    smooth in the body and the plane: its derivative is the section's wherever the hull's
    vertex set is locally fixed, and a fit can evaluate it cheaply near the body the edges
    were picked on (:mod:`springjax.fit_rows`).
    """
    n, e1, e2 = _plane_frame(normal, reference)
    da, db = (a - origin) @ n, (b - origin) @ n
    q = _plane_coordinates(a, b, da, db, da != db, origin, e1, e2)
    chain = q[:n_directions]
    perimeter = jnp.where(valid, _chain_length(jnp.concatenate([chain, chain[:1]])), 0.0)
    pairs = q[n_directions:].reshape(4, 2, 2)
    axes = jnp.where(valid, jnp.max(jnp.sum(pairs * jnp.asarray(_AXES, q.dtype)[:, None, :], axis=-1), axis=1), 0.0)
    return perimeter, axes[0] + axes[2], axes[1] + axes[3]


def _crossings(vertices, edges, origin, normal):
    """The candidate edges' ends' signed distances to the plane, which edges cross it, and how many.

    The distances are taken per vertex and then read per edge end: ``vertices`` is best just
    the edges' own vertices (:class:`springjax.measure_plan.Plan` keeps them so), and the ends'
    positions are read only for the crossing edges that are kept (:func:`_section_points`).
    """
    n = normal / jnp.linalg.norm(normal)
    d = (vertices - origin) @ n
    da, db = d[edges[:, 0]], d[edges[:, 1]]
    # Half-open sides: an end exactly on the plane counts as a crossing. Planes placed at a
    # landmark's height pass through that landmark's vertex, which is often the extreme point
    # of the section (the buttock point for the hip depth); a strict test would drop it.
    crosses = (da > 0) != (db > 0)
    return da, db, crosses, jnp.sum(crosses)


def _fewer_slots_first(compute, counts, slots, max_slots, n_edges):
    """``compute(slots)`` where every crossing count fits ``slots``, else ``compute(max_slots)``.

    A ``lax.cond`` on :func:`_every`, so under ``vmap`` it takes one branch for the whole batch
    (the fast one where every body's counts fit); just ``compute(max_slots)`` where ``slots``
    is ``None`` or would not be fewer.
    """
    if slots is None or slots >= min(max_slots, n_edges):
        return compute(max_slots)
    return jax.lax.cond(_every(counts <= slots), lambda: compute(slots), lambda: compute(max_slots))


@jax.custom_batching.custom_vmap
def _every(flags: jax.Array) -> jax.Array:
    """``jnp.all(flags)``; under ``vmap``, over the whole batch too, and not batched.

    A ``lax.cond`` whose predicate is batched becomes a select that runs both branches for
    every body: the wide path's (1,024 slots per plane) with the fast one's, for bodies that all
    fit the fast one (most of the cost of batched gradients under a caller's ``vmap``). Both
    branches give the same result wherever the fast one applies, so one decision for the batch
    changes no value: the fast branch where every body fits it, else the wide one for all.
    """
    return jnp.all(flags)


@_every.def_vmap
def _every_batched(axis_size, in_batched, flags):
    return jnp.all(flags), False


def _section_points(vertices, edges, crossing, origin, normal, reference, slots, neighbours=None):
    """In-plane points of the ``crossing`` (:func:`_crossings`) of the candidate ``edges``.

    Returns ``(q, crosses, valid, keep)``: (slots, 2) coordinates along e₁, e₂ (``slots`` of
    the crossing edges: more crossings lose points), which slots hold a crossing that counts
    (with ``neighbours``, those of the longest piece: :func:`_longest_piece`), whether there
    are at least two, and (slots,) each slot's candidate edge.
    """
    da, db, crosses, n_cross = crossing
    n_edges = len(edges)
    _, e1, e2 = _plane_frame(normal, reference)
    keep = jnp.arange(n_edges, dtype=jnp.int32)
    if n_edges > slots:
        # Only crossing edges matter, ~40-170 of the 400-12,000 candidates (measured over 400
        # population bodies): keep `slots` of them before scanning the directions.
        keep = _first_crossings(crosses, slots)
        da, db = da[keep], db[keep]
        crosses = jnp.arange(slots) < n_cross  # slot s holds the (s+1)-th crossing edge
    ends = jnp.asarray(edges)[keep]
    q = _plane_coordinates(vertices[ends[:, 0]], vertices[ends[:, 1]], da, db, crosses, origin, e1, e2)
    if neighbours is not None:
        crosses = _longest_piece(q, crosses, keep, neighbours)
        n_cross = jnp.sum(crosses)
    return q, crosses, n_cross >= 2, keep


def _plane_frame(normal, reference):
    """The plane's unit normal n and in-plane axes e₁ (``reference`` projected), e₂ = n × e₁."""
    n = normal / jnp.linalg.norm(normal)
    e1 = reference - jnp.dot(reference, n) * n
    e1 = e1 / jnp.linalg.norm(e1)
    return n, e1, jnp.cross(n, e1)


def _plane_coordinates(a, b, da, db, crosses, origin, e1, e2):
    """(N, 2) in-plane coordinates of the crossings x = a + t (b − a), t = d_a / (d_a − d_b),
    of edges (a, b) whose ends lie d_a, d_b from the plane (the edge's midpoint where not
    ``crosses``)."""
    denom = jnp.where(crosses, da - db, 1.0)
    t = jnp.where(crosses, da / denom, 0.5)
    p = a + t[:, None] * (b - a) - origin
    return jnp.stack([p @ e1, p @ e2], axis=1)


def _first_crossings(crosses: jax.Array, slots: int) -> jax.Array:
    """The indices of the first ``slots`` crossing edges, in order (the last edge's where fewer cross).

    The flags are packed into 32-bit words w_b (edges 32b … 32b + 31), whose crossings c_b =
    popcount(w_b) have the exclusive prefix count C_b = Σ_{b' < b} c_b' (one small triangular
    matrix product; counts below 2²⁴ are exact in float32). Slot s holds the (s + 1)-th
    crossing edge, which lies in the word b(s) = max{b : c_b > 0, C_b ≤ s} as its
    r = s − C_b(s)-th set bit (from 0):

        index(s) = 32·b(s) + max{p < 32 : popcount(w_b(s) ∧ (2ᵖ − 1)) ≤ r},

    b(s) a running maximum over the slots of each non-empty word's index placed at slot C_b (a
    scatter of one value per word, ⌈log₂ slots⌉ shifted maxima), and the bit position a binary
    search of five masked popcounts. A scatter of each crossing edge to its rank would write
    one value per candidate edge, 32 times as many as there are words.
    """
    n = crosses.shape[0]
    n_words = -(-n // 32)
    bits = jnp.pad(crosses, (0, 32 * n_words - n)).reshape(n_words, 32).astype(jnp.uint32)
    word = jnp.sum(bits << np.arange(32, dtype=np.uint32), axis=1, dtype=jnp.uint32)
    count = jax.lax.population_count(word).astype(jnp.float32)
    before = jnp.matmul(
        count, np.triu(np.ones((n_words, n_words), np.float32), 1), precision=jax.lax.Precision.HIGHEST
    ).astype(jnp.int32)
    start = jnp.full((slots,), -1, jnp.int32)
    start = start.at[jnp.where(count > 0, before, slots)].set(jnp.arange(n_words, dtype=jnp.int32), mode="drop")
    shift = 1
    while shift < slots:
        start = jnp.maximum(start, jnp.pad(start[:-shift], (shift, 0), constant_values=-1))
        shift *= 2
    b = jnp.maximum(start, 0)
    rank = (jnp.arange(slots, dtype=jnp.int32) - before[b]).astype(jnp.uint32)
    w = word[b]
    pos = jnp.zeros((slots,), jnp.uint32)
    for step in (16, 8, 4, 2, 1):
        trial = pos + step
        pos = jnp.where(jax.lax.population_count(w & ((jnp.uint32(1) << trial) - 1)) <= rank, trial, pos)
    # A slot s below the number of crossings holds one (its word starts at or before s); the
    # slots past them (no word, or a rank past their word's bits) take the last edge.
    filled = jnp.arange(slots, dtype=jnp.int32) < jnp.sum(count).astype(jnp.int32)
    return jnp.where(filled, 32 * b + pos.astype(jnp.int32), n - 1)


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


def _directions(n_directions, dtype):
    """K unit directions at half steps: (cos θ_k, sin θ_k), θ_k = (k + ½)·2π/K."""
    theta = (jnp.arange(n_directions, dtype=dtype) + 0.5) * (2 * jnp.pi / n_directions)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=1)


def _projections(q, crosses, u):
    # (D, S): a few directions (the support function's axes) × crossing slots, -inf where a
    # slot holds none. Elementwise, not u @ q.T, so it fuses into the max over the slots.
    return jnp.where(crosses[None, :], u[:, :1] * q[:, 0] + u[:, 1:] * q[:, 1], -jnp.inf)


def _hull_index(q, crosses, u):
    """The slot i(k) of the hull vertex q[i(k)] of largest q·u_k for each direction u_k (in order).

    One integer max per direction finds both the largest projection and the largest index
    attaining it. Each projection q·u_k is rounded to an integer number of steps B/2ᵇ, where
    B = max(|q₁| + |q₂|) bounds it and b = 30 − ⌈log₂ slots⌉ (62 − … in float64), so that
    the key ⌊q·u_k·2ᵇ/B⌉·2^⌈log₂ slots⌉ + slot fits an int32 (int64): for 128 slots a step is
    2⁻²³ B, about float32's own resolution at B. Points within a step of each other tie, and
    the larger slot wins, as it does among exactly tied values in the two-pass form (the
    largest projection, then the largest index attaining it), which needs a second pass.
    As u_k turns, the vertices follow the hull in order. No crossing (or NaN): slot 0.
    """
    qs = jax.lax.stop_gradient(q)
    n_slots = q.shape[0]
    bits = max(1, (n_slots - 1).bit_length())
    wide = qs.dtype == jnp.float64
    key_type = jnp.int64 if wide else jnp.int32
    steps = float(2 ** ((62 if wide else 30) - bits))  # |key| < 2^31 (2^63): steps·2^bits + index
    bound = jnp.max(jnp.where(crosses, jnp.abs(qs[:, 0]) + jnp.abs(qs[:, 1]), 0.0))
    scale = steps / jnp.maximum(bound, jnp.finfo(qs.dtype).tiny)
    # An empty slot's point is the origin (its projection 0) and its key the least integer, so
    # it never wins; no (slots, K) select is needed.
    q0 = jnp.where(crosses[:, None], qs, 0.0)
    base = jnp.where(crosses, jnp.arange(n_slots, dtype=key_type), jnp.iinfo(key_type).min)
    us = u * scale
    # (slots, K), reduced over the slots, the directions along the vector lanes: XLA's CPU
    # backend runs this faster than the (K, slots) keys reduced along their rows (the same keys,
    # so the same indices).
    p = q0[:, :1] * us[:, 0] + q0[:, 1:] * us[:, 1]  # |p| ≤ steps where a slot holds a crossing
    key = jnp.round(p).astype(key_type) * (1 << bits) + base[:, None]
    return (jnp.max(key, axis=0) & ((1 << bits) - 1)).astype(jnp.int32)


def _hull_chain(q, crosses, u):
    """The hull vertex q[i(k)] of largest q·u_k for each direction u_k (:func:`_hull_index`)."""
    return q[_hull_index(q, crosses, u)]


def _chain_length(chain):
    """Σ ‖chain[k+1] − chain[k]‖ over an open chain of points."""
    d = chain[1:] - chain[:-1]
    sq = jnp.sum(d * d, axis=1)
    # Repeated vertices (and distinct crossing points at one position, where the plane meets a
    # vertex) give zero-length steps: their norm has no derivative, so they are masked out.
    moving = sq > 0
    return jnp.sum(jnp.where(moving, jnp.sqrt(jnp.where(moving, sq, 1.0)), 0.0))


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


def hull_arc(
    vertices: jax.Array,
    edges: np.ndarray,
    start: jax.Array,
    end: jax.Array,
    bulge: jax.Array,
    offsets: tuple[float, ...] = (0.0,),
    n_directions: int = N_DIRECTIONS,
    max_crossings: int = MAX_CROSSINGS,
    expected_crossings: int | None = None,
) -> jax.Array:
    """Length of a tape laid over the surface from ``start`` to ``end``, bridging hollows.

    The tape lies in the plane that holds the chord c = end − start and the direction
    ``bulge`` (its normal n = c × bulge): the section of ``edges`` by that plane, on the
    ``bulge`` side of the chord and between its ends, is what the tape passes over, and a tape
    pulled taut spans that section's convex side. In plane coordinates q = (⟨x − start, ĉ⟩,
    ⟨x − start, e₂⟩), e₂ = n × ĉ (the part of ``bulge`` across the chord), the crossing points
    with 0 ≤ q₁ ≤ |c| and q₂ > 0 (and those a little past an end that stand steeply there, at
    that end, lowered: :func:`_between_ends`), together with the two ends, have a convex hull
    whose boundary is the chord plus the tape's path, so

        arc = P(hull{start, end, x′_e : q′₂(x_e) > 0}) − |c|,

    walked (see ``_chain_extents``) with the K directions spread over the bulge side only,
    θ_k = (k + ½)π/K from +ĉ to −ĉ: the chain runs from ``end`` over the tape to ``start``.

    ``offsets`` adds parallel planes at start + s·n (their points projected into the middle
    plane): a tape a few centimetres wide lies on both sides of a narrow groove along its path
    (the gluteal cleft, the spine), which the middle plane alone would follow into the groove.

    Args:
        vertices: (V, 3) positions. edges: (E, 2) candidate edges.
        start, end: (3,) the tape's ends (on the surface). bulge: (3,) the side the tape bulges
            to (any length, not along the chord).
        offsets: plane offsets along n, in metres.
        n_directions: K, directions of the hull walk. max_crossings: crossing slots per plane;
            more crossings give NaN. expected_crossings: fewer slots tried first, as in
            :func:`section_extents`.

    Returns:
        The arc length in metres (≥ 0); NaN where a plane crossed more than ``max_crossings``.

    Example:
        >>> th = np.linspace(0, np.pi, 201)  # a half circle of radius 1 in the x-y plane, as a strip
        >>> ring = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1)
        >>> v = jnp.asarray(np.concatenate([ring + [0, 0, -0.1], ring + [0, 0, 0.1]]))
        >>> e = np.array([[i, i + 201] for i in range(201)])
        >>> a = hull_arc(v, e, jnp.array([1.0, 0, 0]), jnp.array([-1.0, 0, 0]), jnp.array([0, 1.0, 0]))
        >>> round(float(a), 3)  # π, less the 200-segment polygon's shortfall
        3.141
    """
    return _hull_arc(
        vertices, jnp.asarray(edges), start, end, bulge, tuple(offsets), n_directions, max_crossings, expected_crossings
    )


@functools.partial(jax.jit, static_argnums=(5, 6, 7, 8))
def _hull_arc(vertices, edges, start, end, bulge, offsets, n_directions, max_crossings, expected_crossings):
    """:func:`hull_arc`, compiled as one program (as :func:`_section_extents`)."""
    planes = arc_planes(vertices, edges, start, end, bulge, offsets)
    counts = planes[-1]

    def arc(slots):
        return _arc(vertices, edges, start, end, bulge, offsets, planes, n_directions, slots)

    out = _fewer_slots_first(arc, counts, expected_crossings, max_crossings, len(edges))
    return overflow_nan((out,), jnp.max(counts), max_crossings)[0]


def arc_planes(vertices, edges, start, end, bulge, offsets=(0.0,)):
    """The planes of :func:`hull_arc` and their crossings: ``(chord, n, origins, crossings, counts)``."""
    chord = end - start
    n = jnp.cross(chord, bulge)
    n = n / jnp.linalg.norm(n)
    origins = [start + s * n for s in offsets]
    crossings = [_crossings(vertices, edges, o, n) for o in origins]
    return chord, n, origins, crossings, jnp.stack([c[-1] for c in crossings])


def _arc(vertices, edges, start, end, bulge, offsets, planes, n_directions, slots):
    """The arc of :func:`hull_arc` in ``slots`` crossing slots per plane (no overflow test).

    The value by walking the hull; the derivatives (a custom JVP, :func:`_arc_tangent`) from
    :func:`_chain_arc` of the points :func:`_arc_chain` picks, as :func:`_extents`."""
    return _walked_arc(vertices, jnp.asarray(edges), start, end, bulge, planes, offsets, n_directions, slots)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8))
def _walked_arc(vertices, edges, start, end, bulge, planes, offsets, n_directions, slots):
    points, counted, _ = _arc_points(vertices, edges, planes, slots)
    chain = _hull_chain(points, counted, _bulge_directions(n_directions, points.dtype))
    return _chain_length(jnp.concatenate([points[-1:], chain, points[-2:-1]]))


def _arc_points(vertices, edges, planes, slots):
    """A tape's points in its plane's coordinates: ``(points, counted, keeps)``.

    ``points`` (P·S + 2, 2): each plane's crossings as :func:`_between_ends` places them, then
    the start (0, 0) and the end (|c|, 0); ``counted`` which of them count; ``keeps`` each
    plane's (S,) candidate edge per slot.
    """
    chord, n, origins, crossings, _ = planes
    length = jnp.linalg.norm(chord)
    e1 = chord / length
    qs, counted, keeps = [], [], []
    for crossing, o in zip(crossings, origins, strict=True):
        # In-plane axes e₁ = ĉ, e₂ = n × ĉ; the offset planes' origins project onto ``start``.
        q, crosses, _, keep = _section_points(vertices, edges, crossing, o, n, e1, slots)
        q, over = _between_ends(q, crosses, length)
        qs.append(q)
        counted.append(over)
        keeps.append(keep)
    zero = jnp.zeros((), q.dtype)
    ends = jnp.stack([zero, zero, length, zero]).reshape(2, 2)
    return jnp.concatenate([*qs, ends]), jnp.concatenate([*counted, jnp.ones(2, bool)]), keeps


def _bulge_directions(n_directions, dtype):
    """K unit directions over the bulge side, θ_k = (k + ½)π/K, from +ĉ to −ĉ."""
    theta = (jnp.arange(n_directions, dtype=dtype) + 0.5) * (jnp.pi / n_directions)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=1)


@_walked_arc.defjvp
def _arc_tangent(offsets, n_directions, slots, primals, tangents):
    """The JVP of :func:`_walked_arc`: that of :func:`_chain_arc` on the points :func:`_arc_chain`
    picks (``planes``' tangents are not read: the chain recomputes them from the ends)."""
    vertices, edges, start, end, bulge, planes = primals
    dv, _, d_start, d_end, d_bulge, _ = tangents
    index, offset, kind = _arc_chain(vertices, edges, planes, offsets, n_directions, slots)
    ends = jnp.asarray(edges)[index]

    def chain(v, s, e, g):
        return _chain_arc(v[ends[:, 0]], v[ends[:, 1]], offset, kind, s, e, g)

    return jax.jvp(chain, (vertices, start, end, bulge), (dv, d_start, d_end, d_bulge))


def _arc_chain(vertices, edges, planes, offsets, n_directions, slots):
    """Which points a tape's arc runs over: ``(index, offset, kind)``, each (K,).

    For each of the K directions of the bulge side (θ_k = (k + ½)π/K, in order), the hull
    vertex of largest projection among the planes' crossings (as :func:`_between_ends` places
    them) and the tape's two ends: ``kind`` 0 for a crossing of candidate edge ``index`` in the
    plane at ``offset`` (metres along n), 1 for the start, 2 for the end. No derivative (as
    :func:`_section_chain`).
    """
    planes, vertices = jax.lax.stop_gradient((planes, vertices))
    points, counted, keeps = _arc_points(vertices, edges, planes, slots)
    i = _hull_index(points, counted, _bulge_directions(n_directions, points.dtype))
    origins = planes[2]
    per_plane = keeps[0].shape[0]  # the crossing slots, or every candidate edge where fewer
    n_points = len(origins) * per_plane
    plane = jnp.minimum(i // per_plane, len(origins) - 1)
    index = jnp.stack(keeps)[plane, i % per_plane]
    kind = jnp.where(i < n_points, 0, i - n_points + 1)
    return index, jnp.asarray(offsets, points.dtype)[plane], kind


def _chain_arc(a, b, offset, kind, start, end, bulge):
    """A tape's arc from the points :func:`_arc_chain` picked, smooth in the body and the ends.

    Crossing k is that of edge (a_k, b_k) with the plane through start + offset_k·n (n ∝ c ×
    ``bulge``, c = end − start), in that plane's coordinates and placed as :func:`_between_ends`
    places it; the ends are (0, 0) and (|c|, 0). The arc is the length of the chain from the
    end over the points to the start. With the points fixed its derivative is the arc's
    wherever the hull's vertex set is locally fixed (see :func:`_chain_extents`).
    """
    chord = end - start
    n = jnp.cross(chord, bulge)
    n = n / jnp.linalg.norm(n)
    length = jnp.linalg.norm(chord)
    origin = start + offset[:, None] * n
    n, e1, e2 = _plane_frame(n, chord / length)
    da, db = jnp.sum((a - origin) * n, axis=1), jnp.sum((b - origin) * n, axis=1)
    q, _ = _between_ends(_plane_coordinates(a, b, da, db, da != db, origin, e1, e2), da != db, length)
    zero = jnp.zeros((), q.dtype)
    at_end = jnp.stack([jnp.where(kind == 2, length, zero), zero * q[:, 1]], axis=1)
    q = jnp.where((kind == 0)[:, None], q, at_end)
    head = jnp.stack([length, zero])[None]
    return _chain_length(jnp.concatenate([head, q, jnp.zeros((1, 2), q.dtype)]))


def _between_ends(q, crosses, length, xp=jnp):
    """The section's points as a tape from (0, 0) to (|c|, 0) passes over them: ``(points, counted)``.

    A point between the ends, 0 ≤ q₁ ≤ |c|, counts where it stands on the bulge side (q₂ > 0).
    A point a distance δ past an end counts at that end, lowered by s·δ (s =
    :data:`END_STEEPNESS`):

        q′ = (clamp(q₁, 0, |c|), q₂ − s·δ),    δ = max(0, −q₁, q₁ − |c|),    counted where q′₂ > 0,

    so skin standing within atan(1/s) of upright at an end (the neck's side at the side neck
    point, which leans a millimetre or two past it) is climbed there, and skin that runs on
    beyond an end is not under the tape. This is the cut at the ends (q₁ ∈ [0, |c|]) made
    continuous: with the cut, the arc jumped as a point of a steep rise crossed an end's line,
    by 4.8 mm on a fitted body's neck base, which stalled the fit there. With q′ a point enters
    or leaves on the chord (q′₂ = 0) and at an end q′ = q, so the arc is continuous in the
    points; and every q′ lies over the chord, so the hull's boundary is the chord and the arc
    the bulge side's walk finds.

    Args:
        q: (S, 2) points in the tape's plane coordinates (q₁ along the chord from the start,
            q₂ towards the bulge); crosses: (S,) which of them are crossings; length: |c|;
            xp: ``jax.numpy``, or ``numpy`` for :mod:`springjax._reference`, which shares the rule.
    """
    past = xp.maximum(xp.maximum(-q[:, 0], q[:, 0] - length), 0.0)
    height = q[:, 1] - END_STEEPNESS * past
    return xp.stack([xp.clip(q[:, 0], 0.0, length), height], axis=1), crosses & (height > 0)
