"""Differentiable body measurements: the paper's 23 semantic parameters and a tailor's tape set.

Every measurement is defined once, on the template, by landmarks and parts, in the table of
:mod:`springjax.measure_table` (rendered in ``docs/measurements.md``, with each one's ISO 8559-1
/ ISO 7250-1 term), placed on a body by :mod:`springjax.measure_plan` and cut by the pure JAX
geometry of :mod:`springjax.sections`. This module is the entry point: it evaluates any vertex
array in correspondence with the template — batched, jit-compiled, differentiable —
through :class:`Measurer` and its one-shot form :func:`measure`.

Kinds (equations in :mod:`springjax.measure_plan` and :mod:`springjax.sections`): straight
lengths between landmarks; tape lengths along the skin (the convex side of the section in the
plane of the tape, so a tape bridges hollows); heights above the floor; girths (the convex-hull
perimeter of a plane section: what a tape reads), breadths and depths; weight from the enclosed
volume. A measurement the body makes impossible to take (a section that crosses more edges than
springjax handles) is NaN in the result and named in :attr:`Measurements.undefined`, with a
warning; the others are unaffected.
"""

import dataclasses
import threading
import warnings
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from . import compile_cache, validate
from ._limits import SETUPS
from ._threads import run_calls
from ._typing import AnyArray
from .errors import InputError
from .measure_eval import evaluator
from .measure_plan import PLANE_OFFSET, RESTRICTED_WIDE_SLOTS, Plan, planes, restricted_plan
from .measure_table import (
    MEASUREMENTS,
    PARAMETER_PARTS,
    SEMANTIC_PARAMETERS,
    TAPE_MEASURES,
    ByName,
    Measurement,
    check_one_name_per_quantity,
    measurement_names,
    resolve_names,
)
from .sections import edge_neighbours, hull_arc, section_extents
from .store import content_hash
from .template import Template, load_template

__all__ = [
    "DEFAULT_DENSITY",
    "MEASUREMENTS",
    "PARAMETER_PARTS",
    "PLANE_OFFSET",
    "SEMANTIC_PARAMETERS",
    "TAPE_MEASURES",
    "ByName",
    "Measurement",
    "Measurements",
    "Measurer",
    "PostureWarning",
    "UndefinedMeasurementWarning",
    "check_one_name_per_quantity",
    "edge_neighbours",
    "fit_plan",
    "hull_arc",
    "measure",
    "measurement_names",
    "planes",
    "resolve_names",
    "restricted_evaluator",
    "section_extents",
]

# Whole-body density, kg/m³. Lean tissue is about 1,060-1,100 and fat about 900, so bodies are
# 1,010-1,070 without air (hydrostatic weighing, residual lung volume removed); a scanned or
# modelled surface also encloses the air in the lungs at normal breathing (2-3 L, 3-5% of the
# volume), which brings the density of the enclosed volume close to water's. 1,000 kg/m³ is that
# value; pass ``density`` for a population where it is known.
DEFAULT_DENSITY = 1000.0


class UndefinedMeasurementWarning(UserWarning):
    """Some measurements could not be taken on some bodies (their values are NaN)."""


class PostureWarning(UserWarning):
    """A body is posed: a limb stands more than :data:`springjax.validate.POSE_LIMIT` degrees
    from the template's standing pose, in which the measurements are defined (a seated body's
    stature, hip and thigh girths, a walking one's leg lengths are not the standing ones).
    Unpose it first: a registered scan's ``rest_vertices``, or :func:`springjax.pose.unpose`."""


def _check_values(given, flat, template: Template) -> None:
    """:func:`validate.body_values` of the bodies as given, then a :class:`PostureWarning` where
    one of them, ``flat`` (N, V, 3), is posed (:func:`validate.posture_problem`)."""
    validate.body_values(given, template)
    found = validate.posture_problem(np.asarray(flat), template)  # a view of a concrete JAX array
    if found is not None:
        i, segment, angle = found
        which = f"body {i} of {len(flat)}" if len(flat) > 1 else "the body"
        warnings.warn(
            f"{which} is posed: its {segment} is turned {angle:.0f}° from the template's standing pose "
            f"(shape alone turns it by under {validate.POSE_LIMIT:.0f}°), and the measurements are defined "
            "standing. Measure it unposed: a registered scan's result.rest_vertices, or "
            "springjax.pose.unpose(skeleton, vertices, pose) where its pose is known",
            PostureWarning,
            stacklevel=4,
        )


class Measurements(ByName):
    """``{name: value array}``, and :attr:`undefined`: ``{name: reason}`` for those that are NaN somewhere.

    Keyed by canonical names; a lookup by an alias finds its measurement (``m["waist"]``). A JAX
    pytree (the values are its leaves), so it can be returned from ``jit``. ``undefined`` is
    empty when every measurement was taken.
    """

    undefined: dict[str, str]

    def __init__(self, values=(), undefined=None):
        super().__init__(values)
        self.undefined = dict(undefined or {})


jax.tree_util.register_pytree_node(
    Measurements,
    lambda m: (list(m.values()), (tuple(m), tuple(m.undefined.items()))),
    lambda aux, values: Measurements(zip(aux[0], values, strict=True), dict(aux[1])),
)
jax.tree_util.register_pytree_node(
    ByName, lambda m: (list(m.values()), tuple(m)), lambda keys, values: ByName(zip(keys, values, strict=True))
)


def _plan(template: Template) -> Plan:
    """The plan of every measurement on ``template``, built once per template and kept in
    :data:`springjax._limits.SETUPS`."""
    return SETUPS.get("indices", template, None, lambda: Plan.build(template))


def fit_plan(template: Template, mode: str = "fast") -> Plan:
    """The plan of every measurement on ``template``, on the vertices of the whole body, as a
    fit's :class:`~springjax.fit_rows.Loops` evaluate it: ``"fast"`` holds each plane's fast
    slots (a plane that crosses more makes the measurement NaN), ``"wide"``
    :data:`~springjax.measure_plan.RESTRICTED_WIDE_SLOTS` crossings, the most
    :func:`restricted_evaluator` holds."""
    return dataclasses.replace(_plan(template), mode=mode, wide_slots=RESTRICTED_WIDE_SLOTS)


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
        ``one(v_sub, density)`` → (len(names),) array for ``v_sub = vertices[index]``, jitted:
        called on concrete arrays it runs as one compiled program, and under a caller's trace
        it is a nested call in the caller's program.

    Example:
        >>> t = load_template()
        >>> index, one = restricted_evaluator(["stature"], t, t.floor_vertices)
        >>> abs(float(one(jnp.asarray(t.vertices[index]), 1000.0)[0]) - t.stature) < 1e-6
        True
    """
    canon = resolve_names(list(names))
    index, sub = restricted_plan(canon, _plan(template), template.n_vertices, floor_vertices)
    return index, jax.jit(evaluator(canon, sub))


# A compiled measurement program is specialised to its batch size, and each costs seconds to
# compile and ~1,300 memory maps of machine code (see springjax._limits). So one body has its
# program and more go through in chunks of MEASURE_CHUNK, the last one padded: two programs per
# set-up for any number of bodies. Eight bodies side by side (vmap) measure as fast per body as
# larger chunks, and the chunks of a large batch run on one thread per core.
MEASURE_CHUNK = 8


def _in_chunks(fn, flat: AnyArray, density: jax.Array) -> jax.Array:
    """``fn(flat, density)`` for one body, or in chunks of :data:`MEASURE_CHUNK` bodies, the last
    one padded with copies of its last body; on one thread per core (concrete arrays).

    Every chunk of a batch runs the same program, so a body's measurements do not depend on the
    batch it came in or its place there (a program of another batch size can round the last
    bit differently: fused loops of other widths sum in another order). A NumPy ``flat`` is
    cut on the host, so each chunk is copied to the device by the thread that measures it, not
    the whole batch first by the caller."""
    n = flat.shape[0]
    if n in (0, 1, MEASURE_CHUNK):  # one call, no padding: no slicing
        return fn(flat, density)
    xp = np if isinstance(flat, np.ndarray) else jnp

    def run(call):
        lo, hi = call
        part = flat[lo:hi]
        if hi - lo < MEASURE_CHUNK:
            part = xp.concatenate([part, xp.broadcast_to(part[-1:], (MEASURE_CHUNK - (hi - lo), *part.shape[1:]))])
        return fn(part, density)[: hi - lo]

    calls = [(lo, min(lo + MEASURE_CHUNK, n)) for lo in range(0, n, MEASURE_CHUNK)]
    traced = isinstance(flat, jax.core.Tracer) or isinstance(density, jax.core.Tracer)
    parts = [run(c) for c in calls] if traced or len(calls) == 1 else run_calls(run, calls)
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts)


class _StoredProgram:
    """``build()``'s batched program, compiled once per input shape and dtype through the
    program store (:func:`springjax.compile_cache.exported`): a fresh process that measured
    the same names on the same template before loads the program instead of tracing it.

    ``what`` names everything ``build()`` depends on besides springjax's code: the template,
    the names and the plan mode."""

    def __init__(self, build: Callable[[], Callable], what: tuple):
        template, *rest = what
        self.build, self.what = build, (compile_cache.template_digest(template), repr(rest))
        self.compiled: dict[tuple, Callable] = {}
        self._lock = threading.Lock()  # chunks run on several threads; each shape is built once

    @staticmethod
    def _shape(flat: AnyArray, density: jax.Array) -> tuple:
        return (flat.shape, flat.dtype.name, density.dtype.name)

    def ready(self, flat: AnyArray, density: jax.Array) -> bool:
        """Whether the program for this input shape is built (a call runs it, builds nothing)."""
        return self._shape(flat, density) in self.compiled

    def __call__(self, flat: AnyArray, density: jax.Array) -> jax.Array:
        shape = self._shape(flat, density)
        with self._lock:
            if shape not in self.compiled:
                key = "measure-" + content_hash(
                    {}, {"what": [*self.what, repr(shape)], "code": compile_cache.code_key()}
                )
                self.compiled[shape] = compile_cache.exported(key[:32], self.build, flat, density)
        return self.compiled[shape](flat, density)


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
        if template is not None and not isinstance(template, Template):
            raise InputError(
                f"Measurer's first argument is the template, not {type(template).__name__}: "
                "give the names as the second argument or by keyword, e.g. Measurer(names=['stature', 'waist'])"
            )
        self.template = template or load_template()
        self.names = resolve_names(names)
        # The fast program handles as many crossings per plane as a body 4 sd from the
        # population's mean needs; a body whose plane crosses more comes back NaN from it and
        # goes through the wide program (compiled when first needed). Under a caller's trace the
        # one-body evaluator takes the fast path where it fits, the wide one where not.
        self._ones: dict[str, Callable] = {}
        self._programs: dict[str, _StoredProgram] = {}
        self.program = self._program("fast")

    def one(self, mode: str = "both") -> Callable[[jax.Array, jax.Array], jax.Array]:
        """The one-body evaluator ``one(vertices (V, 3), density)`` → (len(names),) of the plan
        mode ``"fast"``, ``"wide"`` or ``"both"`` (fast where the fast slots hold, else wide),
        built on first use: a process that loads its stored programs never needs it.

        It is jitted with ``inline=True``: called on concrete arrays it runs as one compiled
        program (not op by op); under a caller's ``jit``, ``vmap`` or ``grad`` it is traced into
        the caller's program as if it were not jitted.

        A measurement it cannot take is NaN; the other measurements' values and gradients are
        unaffected."""
        if mode not in self._ones:
            self._ones[mode] = jax.jit(evaluator(self.names, _plan(self.template).with_mode(mode)), inline=True)
        return self._ones[mode]

    def _density(self, density, dtype) -> jax.Array:
        """``density`` as a ``dtype`` scalar, the last one kept: a fresh device scalar per call is
        a transfer and a dispatch that repeated calls with one density do not need.

        Under a caller's ``jit`` even a number becomes a tracer of that trace, which is not
        kept: a later trace that closed over it would build a program expecting it as an
        argument its calls never pass (the second call of a ``jax.jit(f)`` traced after a
        ``jax.jit(jax.grad(f))`` failed with "Execution supplied 1 arguments but compiled
        program expected 2")."""
        if isinstance(density, jax.core.Tracer):
            return jnp.asarray(density, dtype=dtype)
        key = (float(density), np.dtype(dtype).name)
        last: tuple = getattr(self, "_last_density", (None, None))  # one read: other threads call too
        if last[0] != key:
            made = jnp.asarray(density, dtype=dtype)
            if isinstance(made, jax.core.Tracer):  # inside a caller's trace: this trace's alone
                return made
            last = (key, made)
            self._last_density = last
        return last[1]

    def _program(self, mode: str) -> "_StoredProgram":
        if mode not in self._programs:

            def build() -> Callable:
                one = self.one(mode)

                def batched(flat, density):
                    if flat.shape[0] == 1:  # one body: no batch axis
                        return one(flat[0], density)[None]
                    return jax.vmap(one, in_axes=(0, None))(flat, density)  # a chunk: at most MEASURE_CHUNK

                return batched

            self._programs[mode] = _StoredProgram(build, (self.template, self.names, mode))
        return self._programs[mode]

    def __call__(
        self,
        vertices: Float[AnyArray, "*batch V 3"],
        *,
        density: float | int = DEFAULT_DENSITY,
        on_undefined: str = "warn",
    ) -> "Measurements":
        """``{name: (…) array}`` in metres (weight in kilograms), in :attr:`names` order: NumPy
        arrays for concrete bodies, JAX arrays under a trace (``jit``, ``grad``, ``vmap``).

        Args:
            vertices: (…, V, 3) bodies in metres; any leading batch dimensions.
            density: body density for ``weight``, kg/m³.
            on_undefined: what a measurement the body makes impossible does (it is NaN for
                that body and named in the result's ``undefined``): ``"warn"`` (an
                :class:`UndefinedMeasurementWarning`), ``"raise"`` (a ``ValueError``) or
                ``"ignore"``. The other measurements are never affected.

        Raises:
            ValueError: wrong shape, NaN, a unit that looks wrong, a density out of range, an
                unknown ``on_undefined``; with ``on_undefined="raise"``, an undefined measurement.

        Warns:
            PostureWarning: a concrete body is posed (a limb more than
                :data:`springjax.validate.POSE_LIMIT` degrees from the template's standing
                pose, in which the measurements are defined); it is measured all the same.
        """
        validate.choice(on_undefined, "on_undefined", ("warn", "raise", "ignore"))
        t = self.template
        given = vertices
        validate.bodies(vertices, t, values=False)
        if not isinstance(density, jax.core.Tracer):
            validate.number(density, "density", low=100, high=5000, hint=" (kg/m³; a body is about 1000)")
        lead = tuple(np.shape(vertices)[:-2])
        if not isinstance(vertices, jax.Array):  # kept on the host: _in_chunks copies it chunk by chunk
            vertices = np.asarray(vertices)
            dtype = jax.dtypes.canonicalize_dtype(vertices.dtype)  # float32 unless x64 is on
            vertices = vertices.reshape(-1, t.n_vertices, 3).astype(dtype, copy=False)
        d = self._density(density, vertices.dtype)
        flat = vertices if vertices.ndim == 3 else vertices.reshape(-1, t.n_vertices, 3)
        traced = isinstance(flat, jax.core.Tracer) or isinstance(d, jax.core.Tracer)
        # One call's program is dispatched before its bodies' values are checked, so the check
        # runs while the program does. Concrete bodies with a traced density, a batch of several
        # chunks (whose threads wait for their programs) and a call that builds its program are
        # checked first; traced bodies have no values to check.
        late = not traced and flat.shape[0] <= MEASURE_CHUNK and self.program.ready(flat, d)
        if not late and not isinstance(flat, jax.core.Tracer):
            _check_values(given, flat, t)
        if traced:
            both = self.one("both")
            vals = jax.vmap(lambda x: both(x, d))(flat) if flat.shape[0] != 1 else both(flat[0], d)[None]
            vals = vals.reshape(*lead, len(self.names))
            return Measurements({n: vals[..., i] for i, n in enumerate(self.names)})
        vals = _in_chunks(self.program, flat, d)
        if late:
            _check_values(given, flat, t)
        host = np.array(vals)  # one transfer (a writable copy), for the NaN check and the result
        redo = np.flatnonzero(np.isnan(host).any(axis=1))
        if len(redo):  # a plane crossed more edges than the fast program holds
            host[redo] = np.asarray(_in_chunks(self._program("wide"), flat[redo], d))
        # Concrete bodies give NumPy columns (views of that copy), as fits and registrations
        # give NumPy results; under a trace (above) they stay JAX arrays.
        columns = host.reshape(*lead, len(self.names))
        out = Measurements((n, columns[..., i]) for i, n in enumerate(self.names))
        nan = np.isnan(host)
        if nan.any():
            for i in np.flatnonzero(nan.any(axis=0)):
                out.undefined[self.names[i]] = (
                    f"undefined on {int(nan[:, i].sum())} of {len(nan)} bodies: a cutting plane crossed more "
                    "edges than springjax handles for a section"
                )
            if on_undefined == "raise":
                raise ValueError(f"measurements undefined on these bodies: {out.undefined}")
            if on_undefined == "warn":
                warnings.warn(
                    f"{sorted(out.undefined)} could not be taken on some bodies and are NaN there "
                    "(see the result's .undefined); the other measurements are unaffected",
                    UndefinedMeasurementWarning,
                    stacklevel=3,
                )
        return out


def measure(
    vertices: Float[AnyArray, "*batch V 3"],
    names: str | Sequence[str] | None = None,
    *,
    density: float | int = DEFAULT_DENSITY,
    template: Template | None = None,
    on_undefined: str = "warn",
) -> Measurements:
    """Measure bodies in correspondence with the template: the one-shot form of :class:`Measurer`.

    The set-up for ``(template, names)`` is kept in :data:`springjax._limits.SETUPS`, so calling
    this again with the same names runs the compiled program instead of compiling it again.

    Args:
        vertices: (…, V, 3) in metres; any leading batch dimensions.
        names: measurement names or aliases (see :data:`MEASUREMENTS`); all by default.
        density: body density for ``weight``, kg/m³.
        template: the template the vertices correspond to (the default template).
        on_undefined: ``"warn"``, ``"raise"`` or ``"ignore"`` (see :meth:`Measurer.__call__`).

    Returns:
        :class:`Measurements`: ``{name: (…) array}`` in metres (weight in kilograms), in the
        order asked; its ``undefined`` names any measurement that is NaN on some body, and why.

    Raises:
        ValueError: wrong shape, NaN, a unit that looks wrong, unknown names.

    Example:
        >>> m = measure(load_template().vertices, ["stature", "waist"])
        >>> sorted(m)
        ['natural_waist_circumference', 'stature']
    """
    t = template or load_template()
    canon = resolve_names(validate.name_list(names))
    measurer = SETUPS.get("measure", t, canon, lambda: Measurer(t, canon))
    return measurer(vertices, density=density, on_undefined=on_undefined)
