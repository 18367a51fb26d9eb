"""Fit a body to tape measurements by gradient-based optimisation (Levenberg–Marquardt).

Unknowns x = [z; b̂]: whitened semantic parameters z, with f = f̄ + Lz and Σ = LLᵀ the
training population's covariance of f, plus K whitened residual PCA coefficients b̂ for what
the 23 parameters cannot express (b = σ_b ⊙ b̂). The body is

    v(x) = generate(f̄ + L z) + b @ B_pca[:K],

and x minimises the sum of squares of the residual vector

    r(x) = [ (measure_t(v(x)) − target_t) / τ_t  for each target t ;   √w · z ;   √w · b̂ ],

i.e. the targets weighted by their tolerances τ (1 mm, 0.1 kg for weight, by default) and a
Mahalanobis prior that keeps the unstated measurements plausible (w = ``prior_weight``;
σ_b = ``residual_scale`` × the PCA coefficients' training sd). Solved by Levenberg–Marquardt
(:class:`~springjax.fit_solver.FitLevenbergMarquardt`) with the Jacobian by reverse mode (few
targets, many unknowns).

v(x) is affine in x (the mappings and the Poisson decoder collapse to one matrix, see
:mod:`springjax.model`), so each measurement is evaluated on just the vertices it reads: the
girths and tapes in a few loops over classes of alike sections and tape links
(:mod:`springjax.fit_rows`), each height and length on its landmarks
(:func:`springjax.measurements.restricted_evaluator`), and weight, which reads the whole
surface, as the cubic form V(x) = Σ T_pqr x̃_p x̃_q x̃_r. The
returned achieved values are those the solver measured at its last accepted point: they
equal :func:`springjax.measure` of the returned body to rounding (the same functions, on the
vertices they read).

The uncertainty of an unstated measurement u is the Gauss–Newton estimate
σ_u = √(g_uᵀ (JᵀJ)⁻¹ g_u), with J = ∂r/∂x and g_u = ∂u/∂x at the solution: the spread of u
over the bodies that fit the targets about as well, under the prior. For it the residual
directions' prior sd is only the part of each PCA coefficient's sd that the semantic
parameters leave unexplained (:func:`~springjax.fit_problem.unexplained_std`; the solve's prior counts the shared
part twice). ``benchmarks/fitting.py`` measures how well these uncertainties are calibrated.

τ is what a target is worth against the prior: the 1 mm default treats every target as exact.
Tapes taken by hand carry errors of several millimetres, which no body meets all together; at
τ = 1 mm the solve bends the body to meet the errors, and it lands further from the person and
beyond the population (``benchmarks/fitting.py --noisy``). Give such targets a tolerance of
their error (``tolerances=0.005`` for 5 mm): the targets then count as r_t ~ N(0, 1) draws.

A :class:`Fitter` is set up once for a model and a set of target names (it holds the compiled
programs and the weight form) and then fits any number of people; :func:`fit_measurements` is
its one-shot form.
"""

import dataclasses
import functools
import numbers
import os
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import compile_cache, validate
from . import model as model_module
from ._limits import SETUPS
from ._threads import run_calls
from .errors import InputError, SolveError
from .fit_problem import (
    TABLE,
    Evaluators,
    FitData,
    Settings,
    fit_data,
    solve_fn,
    solver_controls,
    solver_structure,
    spread_fn,
)
from .fit_rows import looped
from .measurements import MEASUREMENTS, TAPE_MEASURES, ByName, check_one_name_per_quantity, resolve_names
from .model import SpringModel
from .store import atomic_write_bytes, content_hash, npz_bytes, read_npz
from .units import PLAUSIBLE, unit_hint

__all__ = ["FitResult", "Fitter", "fit_measurements", "warm"]

_CHUNK = 16  # people per compiled batch

PROGRAMS = ("shared", "per_target_set")
"""The ways a :class:`Fitter` compiles its solve (its ``programs`` argument)."""

ENV_PROGRAMS = "SPRINGJAX_FIT_PROGRAMS"
"""The default of ``programs`` where it is not given (``shared`` when unset)."""

# How far beyond the training population's 1st–99th percentile range (as a share of its
# width, on each side) a fitted parameter may lie before the fit is called implausible.
RANGE_MARGIN = 0.25


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "vertices",
        "parameters",
        "residual_coefficients",
        "achieved",
        "residuals",
        "missed",
        "success",
        "steps",
        "predicted",
        "uncertainty",
        "prior_distance",
        "implausible",
    ],
    meta_fields=["message"],
)
@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of :func:`fit_measurements` (NumPy arrays with the targets' batch dimensions).

    A pytree (its arrays are the leaves), like :class:`springjax.RegistrationResult`.

    Attributes:
        vertices: (…, V, 3) the fitted body, metres.
        parameters: (…, L) its semantic parameters (as generated, before re-measuring).
        residual_coefficients: (…, K) the PCA residual coefficients used.
        achieved: ``{target: (…)}`` the fitted body's measurements.
        residuals: ``{target: (…)}`` achieved − target (metres, kg).
        missed: ``{target: (…) bool}`` |residual| > tolerance.
        success: (…) bool, the solver converged (optimistix reported success) within its
            step limit.
        steps: (…) solver steps taken.
        predicted: ``{unstated measurement: (…)}`` on the fitted body.
        uncertainty: ``{unstated measurement: (…)}`` Gauss–Newton standard deviation.
        prior_distance: (…) Mahalanobis distance ‖z‖ of the fitted parameters from the
            training population (in standard deviations).
        implausible: (…) bool, the fitted body lies beyond the bodies the model was trained on:
            a semantic parameter, target or predicted measurement outside the training
            population's 1st–99th percentile range widened by :data:`RANGE_MARGIN` of its width
            on each side, or prior_distance > 5.
            Its measurements are then an extrapolation of the model, not a body it has seen.
        message: why ``success`` is false for some fits (empty when every fit converged).
    """

    vertices: np.ndarray
    parameters: np.ndarray
    residual_coefficients: np.ndarray
    achieved: dict[str, np.ndarray]
    residuals: dict[str, np.ndarray]
    missed: dict[str, np.ndarray]
    success: np.ndarray
    steps: np.ndarray
    predicted: dict[str, np.ndarray]
    uncertainty: dict[str, np.ndarray]
    prior_distance: np.ndarray
    implausible: np.ndarray
    message: str

    def may_be_tape_error(self, tolerance: float | None) -> bool:
        """Whether these fits suggest tapes taken by hand, not exactly: two or more targets
        fitted as exact (``tolerance``, the length tolerance the fit was given, is ``None``:
        the 1 mm default), and some target missed or some body beyond the training population.

        Taken as exact, a tape's error of a few millimetres bends the body to meet it; a
        tolerance of that error (``fit_measurements(..., tolerances=0.005)``) lets the prior
        absorb it instead (``benchmarks/fitting.py --noisy``). The command line and the app
        print their hint on this.

        Example::

            fit = fit_measurements(model, targets)
            if fit.may_be_tape_error(None):
                fit = fit_measurements(model, targets, tolerances=0.005)
        """
        missed = any(bool(np.any(m)) for m in self.missed.values())
        return tolerance is None and len(self.residuals) >= 2 and (missed or bool(np.any(self.implausible)))

    def table(self, targets: Mapping[str, float], index: int | None = None) -> str:
        """A plain-text table target / achieved / error (one body, or body ``index``)."""
        pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])
        lines = [f"{'measurement':<34} {'target':>11} {'achieved':>11} {'error':>10}"]
        for name, tval in targets.items():
            canon = resolve_names(name)[0]
            is_kg = MEASUREMENTS[canon].unit == "kg"
            a = float(pick(self.achieved[canon]))
            t = float(np.asarray(tval) if index is None else np.asarray(tval)[index])
            if is_kg:
                lines.append(f"{canon:<34} {t:8.2f} kg {a:8.2f} kg {a - t:+7.3f} kg")
            else:
                lines.append(f"{canon:<34} {100 * t:8.2f} cm {100 * a:8.2f} cm {1000 * (a - t):+7.2f} mm")
        return "\n".join(lines)


def _check_targets(targets: Mapping[str, object]) -> tuple[tuple[str, ...], np.ndarray]:
    """The canonical target names and the (…, T) target values, after checking that every value
    is finite, positive and plausible for a body in metres / kilograms (:mod:`springjax.units`)."""
    if targets is not None and not isinstance(targets, Mapping):
        raise InputError(f"targets must be a mapping {{name: value}}, e.g. {{'stature': 1.78}}, got {targets!r}")
    if not targets:
        raise InputError("no targets given: pass at least one measurement, e.g. {'stature': 1.78}")
    check_one_name_per_quantity(list(targets))
    names = resolve_names(list(targets))
    vals = [np.asarray(v, dtype=np.float32) for v in targets.values()]
    try:
        stacked = np.stack(np.broadcast_arrays(*vals), axis=-1)
    except ValueError as err:
        raise InputError(f"target values must share one batch shape: {[v.shape for v in vals]}") from err
    if stacked.size == 0:
        raise InputError(
            f"the target values are empty arrays (batch shape {stacked.shape[:-1]}): give one person or more"
        )
    for name, arr in zip(names, vals, strict=True):
        unit = MEASUREMENTS[name].unit
        lo, hi = PLAUSIBLE[unit]
        if not np.isfinite(arr).all():
            raise InputError(f"target {name} is not a finite number")
        if (arr <= 0).any():
            raise InputError(f"target {name} must be positive, got {arr.min():g}")
        if (arr > hi).any() or (arr < lo).any():
            bad = float(arr.max() if (arr > hi).any() else arr.min())
            hint = unit_hint(bad, unit)
            raise InputError(
                f"target {name} = {bad:g} {unit} is outside the plausible range [{lo}, {hi}] {unit}.{hint}"
            )
    return names, stacked  # NumPy: a JAX array would compile a conversion program for its shape


class Fitter:
    """Fits bodies to one set of target measurements, set up once and then called per person
    or per batch of people (see the module docstring for the maths).

    Set-up checks the settings, builds the affine body v(x), the restricted evaluators of the
    targets and the unstated measurements, the weight form where weight is involved, and the
    jit-compiled solve and prediction programs (compiled on first use, once for one person and
    once for a chunk of :data:`_CHUNK`). A Fitter built with the same model (the same object)
    and settings shares those programs with the others: they are kept in
    :data:`springjax._limits.SETUPS`. The predictions of the default ``uncertainty_for`` (the
    tape-measure set) are one program for every target set, so a new set compiles its solve
    only. :func:`fit_measurements` is the one-shot form; a service that fits many people keeps
    a Fitter.

    Args:
        model: a :class:`~springjax.SpringModel`.
        target_names: the measurements every call gives values for; names or aliases from
            :data:`springjax.MEASUREMENTS`.
        tolerances: ``{name: τ}`` per-target tolerance (defaults: 1 mm, 0.1 kg for weight), or
            one number τ (metres) for every target in metres, weight keeping its 0.1 kg: for
            tapes taken by hand, their error (e.g. 0.005; see the module docstring).
        prior_weight: w, the weight of the population prior.
        n_residual: K, PCA residual directions used beyond the semantic parameters (0: none).
        residual_scale: prior scale of those directions, as a fraction of their training sd.
            The uncertainties do not use this scale (see the module docstring).
        mapping: ``"local"`` or ``"global"``.
        solver: an optimistix least-squares solver or minimiser (default:
            :class:`~springjax.fit_solver.FitLevenbergMarquardt`).
        max_steps: solver step limit.
        uncertainty_for: unstated measurements to predict with uncertainties (default: the
            tape-measure set, less the targets).
        programs: ``"shared"``: one solve over the whole measurement table, the targets
            marked, serves every target set, and is kept between processes (the first fit
            ever compiles it, minutes; later processes load it); ``"per_target_set"``: a
            smaller program for these targets alone, compiled in each process that uses them
            (tens of seconds). Default: ``$SPRINGJAX_FIT_PROGRAMS``, else ``"shared"``. A
            solver other than the default takes ``"per_target_set"``.

    Example::

        fitter = Fitter(model, ["stature", "chest", "waist"])  # set up (compiles on first use)
        fit = fitter({"stature": 1.78, "chest": 1.00, "waist": 0.86})
        fits = fitter({"stature": [1.6, 1.9], "chest": [0.9, 1.1], "waist": [0.7, 0.9]})
    """

    def __init__(
        self,
        model: SpringModel,
        target_names: str | tuple[str, ...] | list[str],
        *,
        tolerances: Mapping[str, float | int] | float | int | None = None,
        prior_weight: float | int = 1.0,
        n_residual: int = 40,
        residual_scale: float | int = 1.0,
        mapping: str = "local",
        solver: Any = None,
        max_steps: int = 60,
        uncertainty_for: str | tuple[str, ...] | list[str] | None = None,
        programs: str | None = None,
    ):
        if not isinstance(model, SpringModel):
            raise InputError(
                f"model must be a SpringModel (springjax.load_default_model()), got {type(model).__name__}"
            )
        requested = list(validate.name_list(target_names, "target_names") or ())
        if not requested:
            raise InputError("no targets given: pass at least one measurement, e.g. {'stature': 1.78}")
        check_one_name_per_quantity(requested)
        names = resolve_names(requested)
        length_tol = 1e-3
        if isinstance(tolerances, numbers.Real) and not isinstance(tolerances, bool):
            length_tol = validate.number(
                tolerances, "tolerances", low=0, low_open=True, hint=" (metres: e.g. 0.005 for tapes taken by hand)"
            )
            if length_tol >= 0.5:
                raise InputError(
                    f"tolerances={tolerances:g} is in metres and would leave the targets almost unweighed: "
                    "give a tape's error in metres, e.g. 0.005 for 5 mm"
                )
            tolerances = None
        elif tolerances is not None and not isinstance(tolerances, Mapping):
            raise InputError(
                f"tolerances must be a number (metres, for every target in metres) or a mapping "
                f"{{name: tolerance}}, got {type(tolerances).__name__}"
            )
        tol = {n: (0.1 if MEASUREMENTS[n].unit == "kg" else length_tol) for n in names}
        for k, v in (tolerances or {}).items():
            canon = resolve_names(k)[0]
            if canon not in names:
                raise InputError(f"a tolerance is given for {k!r}, which is not a target")
            tol[canon] = validate.number(v, f"tolerance of {k!r}", low=0, low_open=True)
        prior_weight = validate.number(prior_weight, "prior_weight", low=0, low_open=True)
        residual_scale = validate.number(residual_scale, "residual_scale", low=0, low_open=True)
        n_residual = int(validate.number(n_residual, "n_residual", low=0, integer=True))
        max_steps = int(validate.number(max_steps, "max_steps", low=1, integer=True))
        validate.choice(mapping, "mapping", ("local", "global"))
        if solver is not None:
            _check_solver(solver)
        programs = programs if programs is not None else os.environ.get(ENV_PROGRAMS, "shared")
        validate.choice(programs, "programs", PROGRAMS)
        uncertainty_for = validate.name_list(uncertainty_for, "uncertainty_for")
        # The default predictions are of the whole tape-measure set, targets included, in one
        # program that every target set shares (fit_problem.spread_fn); the targets' are dropped.
        spread = (
            TAPE_MEASURES if uncertainty_for is None else tuple(dict.fromkeys(resolve_names(list(uncertainty_for))))
        )
        self.model = model
        self.names = names
        self.unstated = tuple(n for n in spread if n not in names)
        self._picked = np.asarray([spread.index(n) for n in self.unstated], np.int32)
        self.tolerances = tol
        settings = Settings(
            mapping,
            int(min(n_residual, model.pca_basis.shape[0])),
            float(prior_weight),
            float(residual_scale),
            solver,  # None: the default (fit_solver.FitLevenbergMarquardt)
            int(max_steps),
            jax.dtypes.canonicalize_dtype(jnp.float64),  # the default float dtype: the solve's (fit_data)
        )
        self._bounds = _bounds(model, (*model.parameter_names, *self.names, *self.unstated))
        # The default solver solves every target set with one program over the whole table,
        # the targets marked (fit_problem); another solver gets a program of its own targets.
        masked = programs == "shared" and settings.solver is None
        table = TABLE if masked else names
        data_names = TABLE if masked else tuple(dict.fromkeys((*names, *spread)))
        stored = masked and compile_cache.enabled()
        self.settings = settings
        self._structure = (model, table, spread, settings, masked, stored)
        self.programs: _Programs = self._programs("fast")
        # Kept per structure: fits that differ only in the solver's tolerances share the data
        # too, each with its own controls (fit_problem.solver_controls).
        data_key = (data_names, settings._replace(solver=solver_structure(solver)))
        data: FitData = SETUPS.get(
            "fit_data", model, data_key, lambda: _stored_data(model, self.programs, data_names, settings)
        )
        if solver is not None:
            controls = np.asarray(solver_controls(solver), settings.dtype)
            if not np.array_equal(np.asarray(data.controls), controls):
                data = data._replace(controls=jax.device_put(controls))
        self.data = data
        self._rows = np.asarray([table.index(n) for n in names], np.int32)
        self._active = np.zeros(len(table), bool)
        self._active[self._rows] = True

    def _programs(self, mode: str) -> "_Programs":
        """The programs of this fit's structure with the loops' ``mode`` crossing slots."""
        model, table, spread, settings, masked, stored = self._structure
        return SETUPS.get(
            "fit",
            model,
            (table, spread, settings.structure(), masked, mode),
            # The store key hashes the template and springjax's source: only when building.
            lambda: _Programs(model, table, spread, settings, masked, stored, mode),
        )

    def __call__(self, targets: Mapping[str, object], *, throw: bool = False) -> "FitResult":
        """Fit one body per person to ``targets``.

        Args:
            targets: ``{name: value}`` for every target name of this Fitter (names or aliases,
                any order), in metres / kilograms. Values may be arrays of one batch shape
                (one fit per person).
            throw: raise :class:`springjax.SolveError` when a fit does not converge, as
                optimistix's ``throw=True`` does. By default the result says so instead
                (``success`` and ``message``), so a batch returns every fit that did converge.

        Returns:
            A :class:`FitResult` with the targets' batch dimensions. Targets that cannot all be
            met are met as well as the tolerances and prior allow; ``missed`` says which, and
            ``residuals`` by how much.
        """
        return self._fit(*_check_targets(targets), throw=throw)

    def _fit(self, names: tuple[str, ...], target_vec: np.ndarray, *, throw: bool) -> "FitResult":
        """The fits of checked targets (:func:`_check_targets`), columns named by ``names``."""
        if names != self.names:
            if sorted(names) != sorted(self.names):
                raise InputError(f"this Fitter fits {list(self.names)}; the targets given are {list(names)}")
            target_vec = target_vec[..., [names.index(n) for n in self.names]]
        tol_vec = np.asarray([self.tolerances[n] for n in self.names], np.float32)
        lead = target_vec.shape[:-1]
        flat = np.asarray(target_vec, np.float32).reshape(-1, len(self.names))
        p, dt = self.programs, self.settings.dtype
        # Over the table's rows: the targets where they are, 0 and τ = 1 elsewhere (unused).
        table_targets = np.zeros((len(flat), len(p.table)), dt)
        table_targets[:, self._rows] = flat
        table_tol = np.ones(len(p.table), dt)
        table_tol[self._rows] = tol_vec
        # The unstated predictions run after the solve, as programs of their own: inside the
        # solve's program they cost several times their separate cost.
        p.prepare(self.data, len(flat), bool(self.unstated))
        out = p.solve(self.data, table_tol, self._active, table_targets)
        # A section that crosses more edges than its fast slots is NaN (a trial step there is
        # rejected): a person whose solution reads one is solved again with wide slots.
        bad = ~np.isfinite(np.asarray(out[3])[:, self._rows]).all(axis=1) | ~np.isfinite(np.asarray(out[7])).all(axis=1)
        if bad.any():
            wide = self._programs("wide")
            wide.prepare(self.data, int(bad.sum()), False)
            out = _replaced(out, bad, wide.solve(self.data, table_tol, self._active, table_targets[bad]))
        *out, x, r = out
        out[3] = np.asarray(out[3])[:, self._rows]  # achieved: the targets' rows
        if not self.unstated:
            pred = sd = np.zeros((len(flat), 0), np.float32)
        else:
            pred, sd = p.predict(self.data, x, r)
            bad = ~np.isfinite(np.asarray(pred)).all(axis=1)
            if bad.any():
                wide = self._programs("wide")
                wide.prepare(self.data, int(bad.sum()), True)
                pred, sd = _replaced((pred, sd), bad, wide.predict(self.data, np.asarray(x)[bad], np.asarray(r)[bad]))
            pred, sd = (np.asarray(a)[:, self._picked] for a in (pred, sd))
        fields = _assemble(
            out, pred, sd, flat.reshape(target_vec.shape), tol_vec, self._bounds, self.names, self.unstated, lead
        )
        # Name-keyed results answer to aliases too: fit.predicted["inseam"].
        fields = {k: ByName(x) if isinstance(x, dict) else x for k, x in fields.items()}
        message = _failures(np.asarray(fields["success"]), self.programs.max_steps)
        if throw and message:
            raise SolveError(message)
        return FitResult(**fields, message=message)


def fit_measurements(
    model: SpringModel,
    targets: Mapping[str, object],
    *,
    tolerances: Mapping[str, float | int] | float | int | None = None,
    prior_weight: float | int = 1.0,
    n_residual: int = 40,
    residual_scale: float | int = 1.0,
    mapping: str = "local",
    solver: Any = None,
    max_steps: int = 60,
    uncertainty_for: str | tuple[str, ...] | list[str] | None = None,
    programs: str | None = None,
    throw: bool = False,
) -> "FitResult":
    """Fit a body to any subset of the measurements: the one-shot form of :class:`Fitter`.

    ``Fitter(model, list(targets), **settings)(targets)``; the compiled programs for the model
    and settings are kept (:data:`springjax._limits.SETUPS`), so the next call with the same
    target names does not compile again. The arguments are :class:`Fitter`'s, and ``throw``
    is :meth:`Fitter.__call__`'s.

    Returns:
        A :class:`FitResult`. Targets that cannot all be met are met as well as the tolerances
        and prior allow; ``missed`` says which, and ``residuals`` by how much.

    Example::

        fit = fit_measurements(model, {"stature": 1.78, "chest": 1.00, "waist": 0.86})
        print(fit.table({"stature": 1.78, "chest": 1.00, "waist": 0.86}))
    """
    names, target_vec = _check_targets(targets)  # bad names and values fail before any set-up
    fitter = Fitter(
        model,
        names,
        tolerances=tolerances,
        prior_weight=prior_weight,
        n_residual=n_residual,
        residual_scale=residual_scale,
        mapping=mapping,
        solver=solver,
        max_steps=max_steps,
        uncertainty_for=uncertainty_for,
        programs=programs,
    )
    return fitter._fit(names, target_vec, throw=throw)


def warm(model: SpringModel, say: Callable[[str], None] = lambda msg: None) -> None:
    """Compile the programs every default fit uses (the solve over the whole table and the
    tape-measure predictions), so that they are in the program store and JAX's compilation
    cache: the first fit of any target set in a later process loads them. Run when the
    default model is built (:data:`springjax.model.AFTER_BUILD`).
    """
    say("compiling the fit programs (once per springjax version)")
    Fitter(model, ("stature",))({"stature": 1.75})


model_module.AFTER_BUILD.append(warm)


def _replaced(outs, rows: np.ndarray, again) -> list:
    """``outs`` (arrays over people) with the people ``rows`` (booleans) taken from ``again``."""
    merged = []
    for a, b in zip(outs, again, strict=True):
        a = np.array(a)
        a[rows] = np.asarray(b)
        merged.append(a)
    return merged


def _failures(success: np.ndarray, max_steps: int) -> str:
    """The message of a result whose fits did not all converge ("" when they did)."""
    if success.all():
        return ""
    if success.ndim == 0:
        return f"the fit did not converge within {max_steps} solver steps"
    bad = np.flatnonzero(~success.ravel())
    which = ", ".join(map(str, bad[:10])) + (", …" if len(bad) > 10 else "")
    return f"{len(bad)} of {success.size} fits did not converge within {max_steps} solver steps (people {which})"


def _bounds(model: SpringModel, names: tuple[str, ...]) -> np.ndarray:
    """(2, N) the range beyond which a fit is implausible, for each of ``names``: the training
    population's 1st–99th percentiles widened by :data:`RANGE_MARGIN` of their width."""
    where = {n: i for i, n in enumerate(model.info["range_names"])}
    lo, hi = np.asarray(model.range_measurements, np.float64)[:, [where[n] for n in names]]
    width = hi - lo
    return np.stack([lo - RANGE_MARGIN * width, hi + RANGE_MARGIN * width]).astype(np.float32)


def _check_solver(solver) -> None:
    """Refuse a ``solver`` that is not an optimistix least-squares solver or minimiser."""
    import optimistix as optx  # noqa: PLC0415 (imported where used: a default fit never needs it)

    if not isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        raise InputError(
            f"solver must be an optimistix least-squares solver or minimiser (e.g. optimistix.LevenbergMarquardt("
            f"rtol=1e-6, atol=1e-6)), or None for the default, got {type(solver).__name__}"
        )


def __getattr__(name: str):
    # FitLevenbergMarquardt is springjax.fit_solver's: importing it loads optimistix, which a
    # fit whose solve is stored does not need.
    if name == "FitLevenbergMarquardt":
        from .fit_solver import FitLevenbergMarquardt  # noqa: PLC0415 (see the comment)

        return FitLevenbergMarquardt
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _assemble(out, pred, sd, target_vec, tol_vec, bounds, names, unstated, lead) -> dict:
    """The :class:`FitResult` fields from the flat solver outputs (NumPy arrays)."""
    out = [np.asarray(a).reshape((*lead, *np.shape(a)[1:])) for a in (*out, pred, sd)]
    verts, params, b, achieved, ok, steps, dist, pred, sd = out
    target_vec, tol_vec = np.asarray(target_vec), np.asarray(tol_vec)
    ach = {n: achieved[..., i] for i, n in enumerate(names)}
    every = np.concatenate([params, achieved.astype(params.dtype), pred.astype(params.dtype)], axis=-1)
    res = {n: np.asarray(ach[n] - target_vec[..., i].astype(ach[n].dtype)) for i, n in enumerate(names)}
    bounds = bounds.astype(every.dtype)
    return dict(
        vertices=verts,
        parameters=params,
        residual_coefficients=b,
        achieved=ach,
        residuals=res,
        missed={n: np.asarray(np.abs(res[n]) > tol_vec[i].astype(res[n].dtype)) for i, n in enumerate(names)},
        success=ok,
        steps=steps,
        predicted={n: pred[..., i] for i, n in enumerate(unstated)},
        uncertainty={n: sd[..., i] for i, n in enumerate(unstated)},
        prior_distance=dist,
        implausible=np.asarray((dist > 5.0) | ((every < bounds[0]) | (every > bounds[1])).any(axis=-1)),
    )


def _in_chunks(one, many, batched: tuple, shared: tuple = ()):
    """A function over the leading axis of the ``batched`` arrays: ``many`` does a chunk of
    :data:`_CHUNK` people at once and ``one`` a chunk of one.

    On a CPU every person is a call of ``one`` (``many`` is ``None``), on as many threads as
    there are cores (:func:`~springjax._threads.run_calls`): one program runs its many small
    operations one after another on one core, and XLA runs programs called from different
    threads side by side. On an accelerator the full chunks go to ``many`` and the rest one by
    one, so any number of people compiles two programs.
    """
    n = batched[0].shape[0]
    full = 0 if many is None else n - n % _CHUNK
    calls = [(many, i, i + _CHUNK) for i in range(0, full, _CHUNK)] + [(one, i, i + 1) for i in range(full, n)]

    def run(call):
        fn, lo, hi = call
        return fn(*shared, *(a if n == 1 else a[lo:hi] for a in batched))

    parts = run_calls(run, calls)
    return parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)


def _batch_of_one(*outs):
    return jax.tree_util.tree_map(lambda y: y[None], outs)


def _batched(fn: Callable, n_shared: int) -> tuple[Callable, Callable | None]:
    """``(one, many)`` of a one-person ``fn(data, *shared, *per_person)`` (``n_shared`` shared
    arguments after the data, then the per-person ones): a batch of one, and on an
    accelerator a vmapped chunk of :data:`_CHUNK` (on a CPU, ``None``: see :func:`_in_chunks`;
    vmapped, a solve steps until its slowest person has converged, and a step's work is
    compute, not the dispatch of many small operations that side by side would share: a
    vmapped chunk of 16 took longer per person than one person per call, both for the full
    tape set and for four girths, and with the table's target rows masked or not)."""

    def one(data, *args):
        shared, per_person = args[:n_shared], args[n_shared:]
        return _batch_of_one(*fn(data, *shared, *(a[0] for a in per_person)))

    def many(data, *args):
        n_person = len(args) - n_shared
        return jax.vmap(fn, in_axes=(None, *[None] * n_shared, *[0] * n_person))(data, *args)

    return one, (None if jax.default_backend() == "cpu" else many)


class _Programs:
    """The compiled solve and predictions of one fit structure (model, rows, spread set,
    :meth:`Settings.structure`), each built on first use: ``solve("one")`` and
    ``spread("one")`` for a batch of one, ``"many"`` for a chunk (``None`` on a CPU).

    ``stored``: they go through the program store (:func:`compile_cache.exported`): a fresh
    process loads them instead of tracing them, and builds the :class:`Evaluators` only if
    one is missing there.

    A masked solve (over the whole table, whose rows include every spread set) is the same
    program whatever the spread set: it is kept once per structure (``SETUPS`` kind
    ``fit_solve``) and stored under a key without the spread set, so a fit with other
    ``uncertainty_for`` neither traces nor compiles it again."""

    def __init__(
        self, model, table: tuple, spread: tuple, settings: Settings, masked: bool, stored: bool, mode: str = "fast"
    ):
        self.model, self.table, self.spread_names, self.settings = model, table, spread, settings
        self.masked, self.max_steps, self.mode = masked, settings.max_steps, mode
        self.keys = {
            "solve": _program_key(model, table, () if masked else spread, settings, mode) if stored else None,
            "spread": _program_key(model, table, spread, settings, mode) if stored else None,
        }
        self.stored = stored  # the fit data is stored beside the programs too
        self.built: dict = {}

    def evaluators(self) -> Evaluators:
        names = tuple(dict.fromkeys((*self.table, *self.spread_names)))  # the table alone when masked
        # Per dtype: JAX keeps the device copy of a NumPy constant a trace has captured, so the
        # evaluators' int64 indices, captured by a float64 fit, would come back int64 in a
        # float32 one and fail strict promotion there.
        key = (names, self.settings.dtype, self.mode)
        return SETUPS.get("fit_eval", self.model, key, lambda: Evaluators(self.model, names, self.mode))

    def _compiled(self, what: str, kind: str, args: tuple):
        """The compiled ``what`` ("solve" or "spread") for a batch ``kind`` ("one", "many"),
        for arguments shaped like ``args`` (arrays or :class:`jax.ShapeDtypeStruct`)."""
        if (what, kind) not in self.built:

            def build():
                ev = self.evaluators()
                if what == "solve":
                    fn = solve_fn(ev, self.table, self.settings, masked=self.masked)
                else:
                    fn = spread_fn(ev, self.spread_names)
                one, many = _batched(fn, 2 if what == "solve" else 0)
                return one if kind == "one" else many

            key = self._store_key(what, kind)

            def compiled():
                return compile_cache.exported(key, build, *args).lower(*args).compile()

            if what == "solve" and self.masked:
                structure = (self.table, self.settings.structure(), self.mode, kind)
                self.built[what, kind] = SETUPS.get("fit_solve", self.model, structure, compiled)
            else:
                self.built[what, kind] = compiled()
        return self.built[what, kind]

    def _store_key(self, what: str, kind: str) -> str | None:
        """The program store's key of ``what`` for a batch ``kind`` (``None``: not stored)."""
        return None if self.keys[what] is None else f"{self.keys[what]}-{what}-{kind}"

    def prepare(self, data: FitData, n_people: int, spread: bool) -> None:
        """Compile (or load) the programs a fit of ``n_people`` needs, side by side on the CPU's
        cores: loading a program from the caches is XLA work that leaves Python free."""
        dt, n_x = self.settings.dtype, data.rows.shape[0]
        sizes = ["one"] + (["many"] if jax.default_backend() != "cpu" and n_people >= _CHUNK else [])
        todo: list[tuple[str, str, tuple]] = []
        for kind in sizes:
            b = 1 if kind == "one" else _CHUNK
            table = jax.ShapeDtypeStruct((len(self.table),), dt)
            active = jax.ShapeDtypeStruct((len(self.table),), jnp.bool_)
            todo.append(("solve", kind, (data, table, active, jax.ShapeDtypeStruct((b, len(self.table)), dt))))
            if spread:
                x, r = jax.ShapeDtypeStruct((b, n_x), dt), jax.ShapeDtypeStruct((b, n_x, n_x), dt)
                todo.append(("spread", kind, (data, x, r)))
        todo = [t for t in todo if t[:2] not in self.built]
        keys = [self._store_key(w, k) for w, k, _ in todo]
        if not all(key is not None and compile_cache.is_stored(key) for key in keys):
            # Something is traced: in this thread, under its configuration (jax.enable_x64 and
            # the like are thread-local), one program after the other.
            for t in todo:
                self._compiled(*t)
            return
        x64 = jax.dtypes.canonicalize_dtype(jnp.float64) == jnp.float64  # this thread's setting

        def load(t):
            with jax.enable_x64(x64):
                return self._compiled(*t)

        run_calls(load, todo)

    def solve(self, data: FitData, tol, active, target):
        """The outputs of :func:`~springjax.fit_problem.solve_fn` for every person (rows of ``target``)."""
        return self._run("solve", (data, tol, active), (target,))

    def predict(self, data: FitData, x, r):
        """(values, sd) of the spread set for every person (rows of ``x`` and ``r``)."""
        return self._run("spread", (data,), (x, r))

    def _run(self, what: str, shared: tuple, batched: tuple):
        n = batched[0].shape[0]
        one = self._compiled(what, "one", (*shared, *(a[:1] for a in batched)))
        many = None
        if jax.default_backend() != "cpu" and n >= _CHUNK:
            many = self._compiled(what, "many", (*shared, *(a[:_CHUNK] for a in batched)))
        return _in_chunks(one, many, batched, shared)


def _template_meta(model: SpringModel) -> dict:
    """What a fit program traced from ``model`` depends on besides its data: the template
    (:func:`compile_cache.template_digest`, springjax's code included) and the unknowns' count."""
    return {"template": compile_cache.template_digest(model.template), "n_par": len(model.mean_parameters)}


def _program_key(model: SpringModel, table: tuple, spread: tuple, settings: Settings, mode: str) -> str:
    """The store key of a fit structure's programs: a hash of what they are traced from (the
    template, the unknowns' count, the rows, the spread set, :meth:`Settings.structure` and
    :func:`compile_cache.code_key`); the model's other arrays are data."""
    meta = _template_meta(model)
    return "fit-" + content_hash({}, {**meta, "what": repr((table, spread, settings.structure(), mode))})[:24]


def _data_key(model: SpringModel, names: tuple, settings: Settings) -> str:
    """The store key of a :class:`FitData`: a hash of the model arrays it is built from, the
    names and the settings."""
    basis, offset = model.linear_map(settings.mapping)
    arrays = {
        "basis": np.asarray(basis),
        "offset": np.asarray(offset),
        "pca_basis": np.asarray(model.pca_basis)[: settings.n_residual],  # sliced in NumPy: no program
        "pca_std": np.asarray(model.pca_std),
        "cov": np.asarray(model.cov_parameters),
        "mean": np.asarray(model.mean_parameters),
        "global_map": np.asarray(model.global_map),
    }
    return "fitdata-" + content_hash(arrays, {**_template_meta(model), "what": repr((names, settings))})[:24]


def _stored_data(model: SpringModel, programs: _Programs, names: tuple, settings: Settings) -> FitData:
    """The :class:`FitData` of ``names``, from the program store when it has them (and the
    programs go through it)."""
    path = None
    if programs.stored:
        path = compile_cache.program_dir() / f"{_data_key(model, names, settings)}.npz"
    if path is not None:
        try:
            z = read_npz(path)
            # device_put, not jnp.asarray: the latter compiles a small conversion program for
            # each new shape, one for each of a fit's ~130 arrays in a fresh process.
            return FitData(
                **{f: jax.device_put(z[f]) for f in FitData._fields if f != "subs"},
                subs={
                    n: (jax.device_put(z[f"sub/{n}"]), jax.device_put(z[f"base/{n}"]))
                    for n in names
                    if n != "weight" and not looped(n)
                },
            )
        except (OSError, KeyError, ValueError):  # absent or damaged: build it again
            pass
    data = fit_data(model, programs.evaluators(), settings)
    data = data._replace(subs={n: data.subs[n] for n in names if n in data.subs})
    if path is not None:
        arrays = {f: np.asarray(getattr(data, f)) for f in FitData._fields if f != "subs"}
        for n, (sub, base) in data.subs.items():
            arrays[f"sub/{n}"], arrays[f"base/{n}"] = np.asarray(sub), np.asarray(base)
        try:
            atomic_write_bytes(path, npz_bytes(arrays))
        except OSError:  # a read-only cache: this process still has the data
            pass
    return data
