"""A fit's girths and tapes along the skin as a few loops, one per class of alike rows.

A fit needs each target measurement's value and gradient w.r.t. its unknowns x
(:mod:`springjax.fit_problem`). Written out measurement by measurement, the table's 23 sections
and 24 tape links would be 47 copies of the section and hull code, each with its reverse pass:
most of the solve's program, whose size sets how long XLA takes to load it in a fresh process.
Here the rows that cut the body form classes of alike size, as in
:mod:`springjax.measure_eval`: a section measurement's final section (``"section"``), each
plane an extremum girth picks from (``"pick"``), each tape link (``"link"``). A class is one
``lax.fori_loop`` over its active rows, so its code is compiled once, whatever the number of
rows. Row j's body gathers the row's vertices from one bank of them, its edges, and its plane
or tape ends, then computes

    m_j(x) = f_j(v_j(x), p_j(x)),   v_j = o_j + x·S_j,
    ∂m_j/∂x = S_j·∂f_j/∂v + (∂p_j/∂x)ᵀ ∂f_j/∂p,

with f_j the class's section (:func:`springjax.sections.section_extents`' perimeter, breadth
or depth) or tape arc (:func:`springjax.sections.hull_arc`). S_j and o_j are the rows and offset
of the row's vertices in the affine body, from the fit's data. p_j is the row's plane (origin,
normal, reference) or tape ends (start, end, bulge). It is placed from the landmarks outside
the loops (:func:`springjax.measure_plan.planes`; a few operations per measurement), with its
Jacobian ∂p/∂x by forward mode, under a ``lax.cond`` that skips it where no measurement that
uses it is active. A row that is not active is not visited. The values are those
of :func:`springjax.measure_eval.evaluator`: the same functions of the same rows, padded as its
classes are padded.
"""

import dataclasses
import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .measure_eval import _Class, _link_class, _pad, _partition, _section_class
from .measure_plan import (
    Plan,
    _ring_normal,
    link_ends,
    link_rows,
    links,
    planes,
    section_key,
    shortest,
    tape_offsets,
)
from .measure_table import MEASUREMENTS, resolve_names
from .sections import N_DIRECTIONS, _every, _first_crossings

__all__ = ["FIT_CLASS_COST", "Loops", "looped"]

FIT_CLASS_COST = 12000
"""A class's fixed cost in :func:`~springjax.measure_eval._partition`'s units (candidate edges;
a crossing slot is :data:`~springjax.measure_eval.SLOT_COST`), six times the measurement
evaluator's: a class is a loop compiled once, and its code is what a fresh process loads. At
four times (8000) the table's 16 classes merged into 10, which cut the program of the whole
table's values and gradients from 45k to 31k HLO lines; the taut links' fans (8 more link
rows) then formed an eleventh loop, a larger program for a fresh process to load. At 12000
they join the other links' loop (10 classes again)."""

_OUTPUT = {"circumference": 0, "breadth": 1, "depth": 2}


def looped(name: str) -> bool:
    """Whether a measurement (a name or an alias) is evaluated by :class:`Loops` (it cuts the body)."""
    m = MEASUREMENTS[resolve_names(name)[0]]
    return m.section_like or m.kind == "surface"


@dataclasses.dataclass(frozen=True)
class _Loop:
    """One class: its rows, the bank vertices each row reads, and their shapes."""

    rows: tuple[int, ...]  # positions in the kind's row list
    index: np.ndarray  # (G, size) each row's vertices in the bank (padded with 0)
    size: int  # the most vertices a row has
    edges: np.ndarray  # (G, E, 2), as indices into the row's vertices
    neighbours: np.ndarray | None  # (G, E, 4) or None
    first: int | None  # crossing slots tried first, else None
    most: int  # the most crossing slots
    offsets: tuple[float, ...] = (0.0,)  # a link class's tape offsets

    def one_row(self, j) -> _Class:
        """The :class:`~springjax.measure_eval._Class` of row ``j`` alone (``j`` traced)."""
        nbrs = None if self.neighbours is None else jnp.asarray(self.neighbours)[j][None]
        return _Class(
            rows=(None,),
            verts=np.arange(self.size, dtype=np.int32)[None],
            edges=jnp.asarray(self.edges)[j][None],
            neighbours=nbrs,
            first=self.first,
            most=self.most,
        )


class Loops:
    """The cutting measurements among ``names`` on the template of ``plan`` (vertex indices of
    the whole body), as looped classes; ``floor`` the vertices among which the lowest lies.

    Attributes:
        names: the measurements evaluated here, in the order of ``names``.
        bank: (NB,) the template vertices any row reads, each once (sorted); a row reads its
            vertices from the bank through its class's ``index``.
        place: (NP,) template vertices the planes and tape ends are placed from (landmarks,
            the faces round the landmarks whose tapes bulge along the normal, the floor).
    """

    def __init__(self, plan: Plan, names: Sequence[str], floor: np.ndarray):
        self.names = tuple(n for n in names if looped(n))
        ms = {n: MEASUREMENTS[resolve_names(n)[0]] for n in self.names}
        self.sections = [n for n in self.names if ms[n].section_like]
        self.sweeps = {n: len(np.linspace(*ms[n].sweep)) for n in self.sections if ms[n].sweep is not None}  # type: ignore[misc]
        self.picks = [(n, i) for n in self.sweeps for i in range(self.sweeps[n])]
        self.surfaces = [n for n in self.names if ms[n].kind == "surface"]
        self.link_of: dict[tuple, tuple] = {}
        fans: dict[tuple, tuple] = {}  # each link's rows: one, or a taut link's fan (consecutive in links)
        self._users: dict[tuple, list[str]] = {}  # the surfaces each row is part of
        for n in self.surfaces:
            for link in links(ms[n]):
                rows = tuple(link_rows(ms[n], link))
                fans.setdefault(rows[0], rows)
                for key in rows:
                    self.link_of.setdefault(key, (ms[n], link))
                    self._users.setdefault(key, []).append(n)
        self._fans = list(fans.values())
        self.links = [k for rows in self._fans for k in rows]  # a row per plane of each link

        # The bank: every vertex a row reads, once. Rows overlap (a sweep's planes, a tape's
        # fan, the two sides' links share most of their vertices): the bank holds 5,587 of the
        # template's vertices where the rows' runs hold 20,219, so the affine body is evaluated
        # there once per call and each row gathers its own.
        keys = [("s", section_key(ms[n])) for n in self.sections] + [("l", k) for k in self.links]

        def verts_of(key):
            return np.asarray(plan.section_verts[key[1]] if key[0] == "s" else plan.link_verts[key[1]], np.int64)

        used = [verts_of(k) for k in dict.fromkeys(keys)]
        self.bank = np.unique(np.concatenate(used)).astype(np.int32) if used else np.zeros(1, np.int32)

        def loops(rows: list, key_of, edges_of, tag_of) -> list[_Loop]:
            keys = [key_of(r) for r in rows]
            sizes = [(len(edges_of(k[1])), plan.slots[k[1]]) for k in keys]
            out = []
            for g in _partition(sizes, [tag_of(r) for r in rows], FIT_CLASS_COST):
                ks = [keys[i] for i in g]
                slots = [plan.crossing_slots(k[1]) for k in ks]
                firsts = [s[0] for s in slots if s[0] is not None]
                nbrs = [plan.section_neighbours.get(k[1]) if k[0] == "s" else None for k in ks]
                runs_g = [np.searchsorted(self.bank, verts_of(k)).astype(np.int32) for k in ks]
                out.append(
                    _Loop(
                        rows=tuple(g),
                        index=_pad(runs_g, 0),
                        size=max(len(r) for r in runs_g),
                        edges=_pad([edges_of(k[1]) for k in ks], 0),
                        neighbours=None if nbrs[0] is None else _pad(nbrs, -1),  # type: ignore[arg-type]
                        first=max(firsts) if firsts else None,
                        most=max(s[1] for s in slots),
                        offsets=tape_offsets(self.link_of[ks[0][1]][0]) if ks[0][0] == "l" else (0.0,),
                    )
                )
            return out

        def has_neighbours(n):
            return plan.section_neighbours.get(section_key(ms[n])) is not None

        self.section_loops = loops(
            self.sections, lambda n: ("s", section_key(ms[n])), plan.section_edges.__getitem__, has_neighbours
        )
        self.pick_loops = loops(
            self.picks,
            lambda r: ("s", section_key(ms[r[0]])),
            plan.section_edges.__getitem__,
            lambda r: has_neighbours(r[0]),
        )
        self.link_loops = loops(
            self.links, lambda k: ("l", k), plan.link_edges.__getitem__, lambda k: tape_offsets(self.link_of[k][0])
        )

        # The vertices the placement reads, and each landmark's and ring's place among them.
        landmarks = sorted({lm for m in ms.values() for lm in m.landmarks})
        normal_ends = sorted({e for k, (_, link) in self.link_of.items() if link[2] == "normal" for e in link[:2]})
        floor = np.asarray(floor, np.int64)
        need = [np.asarray([plan.landmark_index[n] for n in landmarks], np.int64), floor]
        need += [np.asarray(plan.ring_faces[n], np.int64).ravel() for n in normal_ends]
        self.place = np.unique(np.concatenate(need)).astype(np.int32) if self.names else np.zeros(1, np.int32)
        where = {int(v): i for i, v in enumerate(self.place)}
        self._landmark = {n: where[plan.landmark_index[n]] for n in landmarks}
        self._rings = {n: np.vectorize(where.get)(np.asarray(plan.ring_faces[n])) for n in normal_ends}
        self._floor = np.asarray([where[int(v)] for v in floor], np.int32) if self.surfaces else floor[:0]
        self._ms = ms

    def _items(self) -> list[tuple[str, Callable[[jax.Array], jax.Array], list[str]]]:
        """What is placed from the positions ``p`` of :attr:`place`: (name, ``fn(p)``, the
        measurements that use it) for each section's planes, each tape link's ends and bulge,
        and each surface's term down to the floor."""

        def pos(p, n):
            return p[self._landmark[n]]

        def plane(p, m):
            return jnp.stack([jnp.stack(q) for q in planes([pos(p, lm) for lm in m.landmarks], m, jnp)])

        def ends(p, m, link, rows):
            """(R, 3, 3): start, end and bulge of each of a link's R rows (its fan's planes)."""
            at = {lm: pos(p, lm) for lm in m.landmarks}
            placed = link_ends(jnp, link, at, lambda n: _ring_normal(jnp, p, self._rings[n]), rows)
            return jnp.stack([jnp.stack(e) for e in placed])

        def extra(p, m):
            floor = jnp.min(p[self._floor, 1])
            return pos(p, m.landmarks[-1])[1] - floor if m.to_floor else 0.0 * floor

        out: list[tuple[str, Callable[[jax.Array], jax.Array], list[str]]]
        out = [(f"plane/{n}", functools.partial(plane, m=self._ms[n]), [n]) for n in self.sections]
        out += [
            (
                f"ends/{i}",
                functools.partial(ends, m=m, link=lk, rows=rows),
                self._users[rows[0]],
            )
            for i, rows in enumerate(self._fans)
            for m, lk in [self.link_of[rows[0]]]
        ]
        out += [(f"extra/{n}", functools.partial(extra, m=self._ms[n]), [n]) for n in self.surfaces]
        return out

    def __call__(self, x, bank_rows, bank_offset, place_rows, place_offset, active=None):
        """(values, Jacobian) of :attr:`names` at ``x``: (N,) and (N, n_x), zero where not
        ``active`` ((N,) booleans; ``None``: all).

        ``bank_rows`` (NB, 3, n_x) and ``bank_offset`` (NB, 3) are the affine body at
        :attr:`bank` (vertex-major: a vertex's rows are contiguous, for :func:`_pulled_back`),
        ``place_rows`` (n_x, NP, 3) and ``place_offset`` (NP, 3) at :attr:`place`.
        """
        n_x = x.shape[0]
        if not self.names:
            return jnp.zeros((0,), x.dtype), jnp.zeros((0, n_x), x.dtype)
        on = {n: (True if active is None else active[i]) for i, n in enumerate(self.names)}

        # Each item and its Jacobian ∂p/∂x = (∂p/∂P)·rows (forward mode, one tangent per
        # unknown), the sections' planes under one ``lax.cond`` and the tapes' ends under
        # another, each computed only where a measurement that uses it is active. (A cond per
        # item, 53 of them for the table, cost more to run than the items it skipped.)
        p_at = place_offset + jnp.tensordot(x, place_rows, axes=1)
        placed, jac = {}, {}
        groups: dict[bool, list] = {}
        for item in self._items():
            groups.setdefault(item[0].startswith("plane/"), []).append(item)
        for items in groups.values():

            def linearised(items=items):
                def all_of(p):
                    return [fn(p) for _, fn, _ in items]

                tangents = jax.vmap(lambda t: jax.jvp(all_of, (p_at,), (t,))[1])(place_rows)
                return all_of(p_at), [jnp.moveaxis(t, 0, -1) for t in tangents]

            if active is None:
                values, tangents = linearised()
            else:
                zero = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(linearised))
                used = jnp.any(jnp.stack([jnp.asarray(on[u], bool) for _, _, users in items for u in users]))
                values, tangents = jax.lax.cond(used, linearised, lambda zero=zero: zero)
            for (key, _, _), value, tangent in zip(items, values, tangents, strict=True):
                placed[key], jac[key] = value, tangent
        if self.links:
            placed["ends"] = jnp.concatenate([placed[f"ends/{i}"] for i in range(len(self._fans))])
            jac["ends"] = jnp.concatenate([jac[f"ends/{i}"] for i in range(len(self._fans))])
        if self.surfaces:
            placed["extra"] = jnp.stack([placed[f"extra/{n}"] for n in self.surfaces])
            jac["extra"] = jnp.stack([jac[f"extra/{n}"] for n in self.surfaces])

        def flags(rows):
            if active is None:
                return None
            return jnp.stack([jnp.asarray(r, bool) for r in rows])

        def visit(loop: _Loop, row_on, body, init):
            """``body(j, carry)`` for each active row ``j`` of ``loop`` (position in the class)."""
            if row_on is None:
                return jax.lax.fori_loop(0, len(loop.rows), body, init)
            order = jnp.nonzero(row_on, size=len(loop.rows), fill_value=0)[0].astype(jnp.int32)
            count = jnp.sum(row_on.astype(jnp.int32))
            return jax.lax.fori_loop(0, count, lambda i, c: body(order[i], c), init)

        # The body at the bank, once: skipped where no row is active (a fit to heights alone).
        def body_at_bank():
            return bank_offset + bank_rows @ x

        if active is None:
            v_bank = body_at_bank()
        else:
            any_on = jnp.any(jnp.stack([jnp.asarray(on[n], bool) for n in self.names]))
            v_bank = jax.lax.cond(any_on, body_at_bank, lambda: jnp.zeros_like(bank_offset))

        def gathered(loop: _Loop, j):
            """Row ``j``'s vertices in the bank, and the body there."""
            index = jnp.asarray(loop.index)[j]
            return index, v_bank[index]

        # The planes an extremum girth picks from: values only (the pick is not differentiated).
        walked = {}
        for loop in self.pick_loops:
            rows = [self.picks[r] for r in loop.rows]
            plane = jnp.stack([placed[f"plane/{n}"][i] for n, i in rows])

            def pick(j, perims, loop=loop, plane=plane):
                _, v = gathered(loop, j)
                pl = jax.lax.stop_gradient(plane[j])
                (per,), counts = _section_class(loop.one_row(j), jax.lax.stop_gradient(v), [tuple(pl)], pick=True)
                return perims.at[j].set(jnp.where(counts[0] > loop.most, jnp.inf, per[0]))

            perims = visit(loop, flags([on[n] for n, _ in rows]), pick, jnp.zeros(len(rows), x.dtype))
            walked.update({row: perims[j] for j, row in enumerate(rows)})
        chosen, overflow = {}, {}
        for n, count in self.sweeps.items():
            sign = 1.0 if self._ms[n].extremum == "max" else -1.0
            perims = jnp.stack([walked[(n, i)] for i in range(count)])
            best = jnp.argmax(jnp.where(jnp.isinf(perims), jnp.inf, sign * perims))
            chosen[n] = (placed[f"plane/{n}"][best], jac[f"plane/{n}"][best])
            overflow[n] = jnp.isinf(perims[best])

        def differentiated(loop: _Loop, where: list, cut, row_on):
            """Each row's value and gradient: f(v, p) by ``cut``, p and ∂p/∂x from ``where``."""
            p = jnp.stack([w[0] for w in where])
            dp = jnp.stack([w[1] for w in where])

            def body(j, carry):
                vals, grads = carry
                index, v = gathered(loop, j)
                val, (gv, gp) = jax.value_and_grad(lambda v, q: cut(loop, j, v, q), argnums=(0, 1))(v, p[j])
                g = _pulled_back(gv, bank_rows, index) + jnp.tensordot(gp, dp[j], axes=([0, 1], [0, 1]))
                return vals.at[j].set(val), grads.at[j].set(g)

            g = len(loop.rows)
            return visit(loop, row_on, body, (jnp.zeros(g, x.dtype), jnp.zeros((g, n_x), x.dtype)))

        def section(loop, j, v, q):
            out, _ = _section_class(loop.one_row(j), v, [(q[0], q[1], q[2])])
            kinds = [_OUTPUT[self._ms[self.sections[r]].kind] for r in loop.rows]
            return jnp.stack(out)[:, 0][jnp.asarray(kinds, jnp.int32)[j]]

        def arc(loop, j, v, q):
            return _link_class(loop.one_row(j), v, [(q[0], q[1], q[2])], loop.offsets)[0]

        values: dict[str, tuple] = {}
        for loop in self.section_loops:
            names = [self.sections[r] for r in loop.rows]
            where = [chosen[n] if n in chosen else (placed[f"plane/{n}"][0], jac[f"plane/{n}"][0]) for n in names]
            vals, grads = differentiated(loop, where, section, flags([on[n] for n in names]))
            for j, n in enumerate(names):
                if n in overflow:
                    values[n] = (jnp.where(overflow[n], jnp.nan, vals[j]), jnp.where(overflow[n], 0.0, grads[j]))
                else:
                    values[n] = (vals[j], grads[j])
        arcs = {}
        for loop in self.link_loops:
            keys = [self.links[r] for r in loop.rows]
            where = [(placed["ends"][r], jac["ends"][r]) for r in loop.rows]
            row_on = (
                None if active is None else flags([jnp.any(jnp.stack([on[u] for u in self._users[k]])) for k in keys])
            )
            vals, grads = differentiated(loop, where, arc, row_on)
            arcs.update({k: (vals[j], grads[j]) for j, k in enumerate(keys)})

        def fan(rows):
            """A link's arc and its gradient: its one row's, or the :func:`shortest` of a taut link's fan."""
            if len(rows) == 1:
                return arcs[rows[0]]
            f = jnp.stack([arcs[r][0] for r in rows])
            value, weights = jax.value_and_grad(lambda f: shortest(jnp, list(f)))(f)
            return value, weights @ jnp.stack([arcs[r][1] for r in rows])

        for i, n in enumerate(self.surfaces):
            parts = [fan(link_rows(self._ms[n], link)) for link in links(self._ms[n])]
            values[n] = (sum(a[0] for a in parts) + placed["extra"][i], sum(a[1] for a in parts) + jac["extra"][i])
        vals = jnp.stack([values[n][0] for n in self.names])
        grads = jnp.stack([values[n][1] for n in self.names])
        if active is not None:
            vals = jnp.where(active, vals, 0.0)
            grads = jnp.where(active[:, None], grads, 0.0)
        return vals, grads


SUPPORT = 2 * (N_DIRECTIONS + 8)
"""The most vertices a row's gradient is nonzero at: a section's derivatives are those of the K
hull vertices and 8 axis candidates its walk found (:func:`springjax.sections._extents`), a
tape's of K points, each the crossing of an edge of two vertices."""


def _pulled_back(gv, bank_rows, index):
    """∂m/∂x = Σ_i (∂m/∂v_i)·S_i over the row's vertices i, S_i = ``bank_rows[index[i]]`` (3, n_x).

    Only the vertices of nonzero gradient contribute, at most :data:`SUPPORT` of them (the ends
    of the crossing edges the hull walk found); their rows are gathered and contracted instead
    of all the row's vertices' rows (n_x × 3 values each, mostly multiplied by zero). Should a
    row have more, all its vertices are taken. Under ``vmap`` that is one decision for the
    batch (:func:`~springjax.sections._every`): a batched predicate would turn the ``lax.cond``
    into a select that runs the dense product for every body.
    """

    def dense():
        return jnp.einsum("sc,scx->x", gv, bank_rows[index])

    if gv.shape[0] <= SUPPORT:
        return dense()
    nonzero = jnp.any(gv != 0, axis=1)
    count = jnp.sum(nonzero)

    def sparse():
        at = _first_crossings(nonzero, SUPPORT)
        weight = jnp.where((jnp.arange(SUPPORT) < count)[:, None], gv[at], 0.0)
        return jnp.einsum("sc,scx->x", weight, bank_rows[index[at]])

    return jax.lax.cond(_every(count <= SUPPORT), sparse, dense)
