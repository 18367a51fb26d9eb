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
:mod:`springjax.model`), so each measurement is evaluated on just the vertices it reads
(:func:`springjax.measurements.restricted_evaluator`: its section's edges, its landmarks), and
weight, which reads the whole surface, as the cubic form V(x) = Σ T_pqr x̃_p x̃_q x̃_r. The
returned achieved values are those the solver measured at its last accepted point: they
equal :func:`springjax.measure` of the returned body to rounding (the same functions, on the
vertices they read).

The uncertainty of an unstated measurement u is the Gauss–Newton estimate
σ_u = √(g_uᵀ (JᵀJ)⁻¹ g_u), with J = ∂r/∂x and g_u = ∂u/∂x at the solution: the spread of u
over the bodies that fit the targets about as well, under the prior. For it the residual
directions' prior sd is only the part of each PCA coefficient's sd that the semantic
parameters leave unexplained (:func:`_unexplained_std`; the solve's prior counts the shared
part twice). ``benchmarks/fitting.py`` measures how well these uncertainties are calibrated.

A :class:`Fitter` is set up once for a model and a set of target names (it holds the compiled
programs and the weight form) and then fits any number of people; :func:`fit_measurements` is
its one-shot form.
"""

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import validate
from ._limits import SETUPS
from ._threads import run_calls
from .errors import InputError, SolveError
from .fit_solver import FitLevenbergMarquardt, last_jacobian
from .measurements import (
    DEFAULT_DENSITY,
    MEASUREMENTS,
    TAPE_MEASURES,
    ByName,
    check_one_name_per_quantity,
    resolve_names,
    restricted_evaluator,
)
from .model import SpringModel
from .units import PLAUSIBLE, unit_hint

__all__ = ["FitLevenbergMarquardt", "FitResult", "Fitter", "fit_measurements"]

_CHUNK = 16  # people per compiled batch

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


def _check_targets(targets: Mapping[str, object]) -> tuple[tuple[str, ...], jax.Array]:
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
    return names, jnp.asarray(stacked)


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
        tolerances: ``{name: τ}`` per-target tolerance (defaults: 1 mm, 0.1 kg for weight).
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
        tolerances: Mapping[str, float | int] | None = None,
        prior_weight: float | int = 1.0,
        n_residual: int = 40,
        residual_scale: float | int = 1.0,
        mapping: str = "local",
        solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser | None = None,
        max_steps: int = 60,
        uncertainty_for: str | tuple[str, ...] | list[str] | None = None,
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
        tol = {n: (0.1 if MEASUREMENTS[n].unit == "kg" else 1e-3) for n in names}
        if tolerances is not None and not isinstance(tolerances, Mapping):
            raise InputError(f"tolerances must be a mapping {{name: tolerance}}, got {type(tolerances).__name__}")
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
        uncertainty_for = validate.name_list(uncertainty_for, "uncertainty_for")
        # The default predictions are of the whole tape-measure set, targets included, in one
        # program that every target set shares (_spread_programs); the targets' are dropped.
        spread = (
            TAPE_MEASURES if uncertainty_for is None else tuple(dict.fromkeys(resolve_names(list(uncertainty_for))))
        )
        self.model = model
        self.names = names
        self.unstated = tuple(n for n in spread if n not in names)
        self._picked = np.asarray([spread.index(n) for n in self.unstated], np.int32)
        self.tolerances = tol
        settings = _Settings(
            mapping,
            int(min(n_residual, model.pca_basis.shape[0])),
            float(prior_weight),
            float(residual_scale),
            solver or _DEFAULT_SOLVER,
            int(max_steps),
            jax.dtypes.canonicalize_dtype(jnp.float64),  # the default float dtype: the solve's (_FitProblem)
        )
        self._bounds = _bounds(model, (*model.parameter_names, *self.names, *self.unstated))
        factor = bool(self.unstated)
        self.programs: _Programs = SETUPS.get(
            "fit", model, (names, factor, settings), lambda: _programs(model, names, settings, factor)
        )
        # The predictions depend on the affine body only (not the prior weight, solver or steps).
        body = settings._replace(prior_weight=1.0, solver=_DEFAULT_SOLVER, max_steps=1)
        self.spread: _Spread | None = (
            SETUPS.get("spread", model, (spread, body), lambda: _spread_programs(model, spread, body))
            if self.unstated
            else None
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

    def _fit(self, names: tuple[str, ...], target_vec: jax.Array, *, throw: bool) -> "FitResult":
        """The fits of checked targets (:func:`_check_targets`), columns named by ``names``."""
        if names != self.names:
            if sorted(names) != sorted(self.names):
                raise InputError(f"this Fitter fits {list(self.names)}; the targets given are {list(names)}")
            target_vec = target_vec[..., [names.index(n) for n in self.names]]
        tol_vec = jnp.asarray([self.tolerances[n] for n in self.names], jnp.float32)
        lead = target_vec.shape[:-1]
        flat = target_vec.reshape(-1, len(self.names))
        p = self.programs
        # The unstated predictions run after the solve, as programs of their own: inside the
        # solve's program they cost several times their separate cost.
        *out, x, r = _in_chunks(p.one, p.chunk, (flat,), (tol_vec,))
        if self.spread is None:
            pred, sd = (x[:, :0],) * 2
        else:
            pred, sd = _in_chunks(self.spread.one, self.spread.chunk, (x, r))
            pred, sd = _take_columns(pred, sd, self._picked)
        fields = jax.device_get(
            _assemble(tuple(out), pred, sd, target_vec, tol_vec, self._bounds, self.names, self.unstated, lead)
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
    tolerances: Mapping[str, float | int] | None = None,
    prior_weight: float | int = 1.0,
    n_residual: int = 40,
    residual_scale: float | int = 1.0,
    mapping: str = "local",
    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser | None = None,
    max_steps: int = 60,
    uncertainty_for: str | tuple[str, ...] | list[str] | None = None,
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
    )
    return fitter._fit(names, target_vec, throw=throw)


def _failures(success: np.ndarray, max_steps: int) -> str:
    """The message of a result whose fits did not all converge ("" when they did)."""
    if success.all():
        return ""
    if success.ndim == 0:
        return f"the fit did not converge within {max_steps} solver steps"
    bad = np.flatnonzero(~success.ravel())
    which = ", ".join(map(str, bad[:10])) + (", …" if len(bad) > 10 else "")
    return f"{len(bad)} of {success.size} fits did not converge within {max_steps} solver steps (people {which})"


def _bounds(model: SpringModel, names: tuple[str, ...]) -> jax.Array:
    """(2, N) the range beyond which a fit is implausible, for each of ``names``: the training
    population's 1st–99th percentiles widened by :data:`RANGE_MARGIN` of their width."""
    where = {n: i for i, n in enumerate(model.info["range_names"])}
    lo, hi = np.asarray(model.range_measurements, np.float64)[:, [where[n] for n in names]]
    width = hi - lo
    return jnp.asarray(np.stack([lo - RANGE_MARGIN * width, hi + RANGE_MARGIN * width]), jnp.float32)


@jax.jit
def _take_columns(pred: jax.Array, sd: jax.Array, picked: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The unstated measurements' columns of the shared predictions (one dispatch)."""
    return pred[:, picked], sd[:, picked]


@functools.partial(jax.jit, static_argnames=("names", "unstated", "lead"))
def _assemble(out, pred, sd, target_vec, tol_vec, bounds, names, unstated, lead) -> dict:
    """The :class:`FitResult` fields from the flat solver outputs, in one program (built
    eagerly, the per-measurement dictionaries were a hundred small dispatches)."""
    out = jax.tree_util.tree_map(lambda a: a.reshape(*lead, *a.shape[1:]), (*out, pred, sd))
    verts, params, b, achieved, ok, steps, dist, pred, sd = out
    ach = {n: achieved[..., i] for i, n in enumerate(names)}
    every = jnp.concatenate([params, achieved.astype(params.dtype), pred.astype(params.dtype)], axis=-1)
    res = {n: ach[n] - target_vec[..., i].astype(ach[n].dtype) for i, n in enumerate(names)}
    return dict(
        vertices=verts,
        parameters=params,
        residual_coefficients=b,
        achieved=ach,
        residuals=res,
        missed={n: jnp.abs(res[n]) > tol_vec[i].astype(res[n].dtype) for i, n in enumerate(names)},
        success=ok,
        steps=steps,
        predicted={n: pred[..., i] for i, n in enumerate(unstated)},
        uncertainty={n: sd[..., i] for i, n in enumerate(unstated)},
        prior_distance=dist,
        implausible=(dist > 5.0)
        | ((every < bounds[0].astype(every.dtype)) | (every > bounds[1].astype(every.dtype))).any(axis=-1),
    )


# One default solver object: a fresh default equals it, so the compiled fits are shared.
_DEFAULT_SOLVER = FitLevenbergMarquardt()


class _Settings(NamedTuple):
    """What a fit's compiled programs depend on besides the model and the names."""

    mapping: str
    n_residual: int
    prior_weight: float
    residual_scale: float
    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser
    max_steps: int
    dtype: jnp.dtype


def _unexplained_std(model) -> np.ndarray:
    """(k,) the sd of each PCA coefficient that the semantic parameters leave unexplained.

    The global mapping is the least-squares regression β ≈ M [f; 1] on the training bodies, so
    its residuals are uncorrelated with f and Var(β_k) = (M_f Σ M_fᵀ)_kk + Var(residual_k),
    with Σ the parameters' covariance. Added to generate(f) as independent prior terms, the
    residual directions should carry only the second part: the full sd counts the variance
    they share with f twice.
    """
    m_f = np.asarray(model.global_map, np.float64)[:, :-1]
    explained = np.einsum("kl,lm,km->k", m_f, np.asarray(model.cov_parameters, np.float64), m_f)
    total = np.asarray(model.pca_std, np.float64) ** 2
    return np.sqrt(np.clip(total - explained, 0.0, None))


def _in_chunks(one, many, batched: tuple, shared: tuple = ()):
    """A function over the leading axis of the ``batched`` arrays, in compiled chunks of :data:`_CHUNK`.

    ``many`` does a chunk of :data:`_CHUNK` at once and ``one`` a chunk of one; the last
    partial chunk goes one by one, so any number of people compiles two programs. On a CPU
    the chunks run on as many threads as there are cores (:func:`~springjax._threads.run_calls`):
    one program runs its many small operations one after another on one core, and XLA runs
    programs called from different threads side by side.
    """
    n = batched[0].shape[0]
    full = n - n % _CHUNK
    calls = [(many, i, i + _CHUNK) for i in range(0, full, _CHUNK)] + [(one, i, i + 1) for i in range(full, n)]

    def run(call):
        fn, lo, hi = call
        return fn(*(a if n == 1 else a[lo:hi] for a in batched), *shared)

    parts = run_calls(run, calls)
    return parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *parts)


class _Programs(NamedTuple):
    """The solve programs of one fit set-up: ``core`` (one person, unbatched), and over a
    leading batch axis ``one`` (a batch of one) and ``chunk`` (:data:`_CHUNK` people)."""

    core: Callable
    one: Callable
    chunk: Callable
    max_steps: int


@jax.jit
def _volume_form(rows: jax.Array, offset: jax.Array, faces: jax.Array) -> jax.Array:
    """The enclosed volume of v(x) = offset + x @ rows as a cubic form in x̃ = [x, 1].

    V = (1/6) Σ_f a_f · (b_f × c_f) (divergence theorem), each corner affine in x̃, so
    V(x) = Σ_pqr T_pqr x̃_p x̃_q x̃_r with T_pqr = (1/6) Σ_f ε_ijk A_f[p,i] B_f[q,j] C_f[r,k].
    Built once per model and set of unknowns, 512 faces at a time; evaluating it is then
    (P+1)³ multiply-adds instead of generating and differentiating the whole mesh.

    Args:
        rows: (P, 3V); offset: (3V,); faces: (F, 3) with F a multiple of 512 (pad with
            [0, 0, 0]: a degenerate face adds a·(a×a) = 0).
    """
    n = rows.shape[0] + 1
    m = jnp.concatenate([rows, offset[None]]).reshape(n, -1, 3)

    def chunk(acc, f):
        a, b, c = m[:, f[:, 0]], m[:, f[:, 1]], m[:, f[:, 2]]  # (n, 512, 3)
        cross = jnp.stack(
            [
                b[..., j][:, None] * c[..., k][None] - b[..., k][:, None] * c[..., j][None]
                for j, k in ((1, 2), (2, 0), (0, 1))
            ],
            axis=-1,
        )  # (n, n, 512, 3): b_q × c_r
        return acc + jnp.einsum("pfa,qrfa->pqr", a, cross), None

    form, _ = jax.lax.scan(chunk, jnp.zeros((n, n, n), rows.dtype), faces.reshape(-1, 512, 3))
    return form / 6.0


def _padded_faces(faces: np.ndarray) -> jax.Array:
    pad = -len(faces) % 512
    return jnp.asarray(np.concatenate([faces, np.zeros((pad, 3), faces.dtype)]))


class _FitProblem:
    """The least-squares problem of one model, target set and settings: the affine body v(x),
    the measurements on it, the residual r(x) of the module docstring, and the spread of the
    unstated measurements at a solution.

    Built in NumPy float64, then cast to the solve's dtype (JAX's default float dtype:
    optimistix builds parts of its operators in it, and the residuals must match them).
    """

    def __init__(self, model: SpringModel, names: tuple, settings: _Settings, *, factor: bool = False):
        dt = settings.dtype
        k_res = settings.n_residual
        self.names, self.factor, self.settings = names, factor, settings
        self.n_par = n_par = len(model.mean_parameters)
        self.n_vert = n_vert = model.template.n_vertices
        cov = np.asarray(model.cov_parameters, np.float64)
        chol = np.linalg.cholesky(cov + 1e-10 * np.eye(n_par))
        basis, offset = (np.asarray(a, np.float64) for a in model.linear_map(settings.mapping))
        fbar = np.asarray(model.mean_parameters, np.float64)
        # The body is affine in the unknowns: v(x) = offset0 + x @ rows, with the whitened
        # parameters' rows Lᵀ B and the residual PCA directions' rows (up to the floor shift,
        # which no measurement sees: heights are differences, horizontal planes follow landmarks).
        # The residual directions are whitened too (b = σ_b·b̂, rows σ_b·B_pca): every unknown is
        # O(1), so one damping and one step tolerance suit all of them.
        sigma_b = np.asarray(model.pca_std[:k_res], np.float64) * settings.residual_scale
        # The uncertainties take the residual directions' prior from what the semantic parameters
        # leave of them (see _unexplained_std); the solve keeps the wider one, which reaches more
        # targets. In the whitened unknowns that rescales the prior rows of b̂ by σ_b / σ_b'.
        self.b_rows_scale = jnp.asarray(sigma_b / np.maximum(_unexplained_std(model)[:k_res], 1e-6 * sigma_b), dt)
        rows = np.concatenate([chol.T @ basis, sigma_b[:, None] * np.asarray(model.pca_basis[:k_res], np.float64)])
        offset0 = fbar @ basis + offset
        # int32, a copy: JAX keeps the device copy of a NumPy constant it has captured, so the
        # template's own int64 array, captured by a float64 fit, would come back int64 in a
        # float32 one and fail strict promotion there.
        self.soles = soles = np.array(model.template.floor_vertices, np.int32)
        self.sqrt_w = jnp.sqrt(jnp.asarray(settings.prior_weight, dt))
        self.rows = jnp.asarray(rows, dt)
        self.offset = jnp.asarray(offset0, dt)
        self.fbar = jnp.asarray(fbar, dt)
        self.chol = jnp.asarray(chol, dt)
        self.sigma_b = jnp.asarray(sigma_b, dt)
        self.density = jnp.asarray(DEFAULT_DENSITY, dt)
        # Each measurement reads a few hundred to a few thousand vertices (its section's edges,
        # its landmarks): generate and differentiate only those. Weight reads the whole surface,
        # so it is a cubic form in x instead, shared by every target set of this model and these
        # unknowns (it does not depend on the targets).
        self.evaluators = {}
        for n in names:
            if n == "weight":
                key = (settings.mapping, k_res, settings.residual_scale, dt)
                faces = _padded_faces(np.asarray(model.template.faces))
                form = SETUPS.get(
                    "weight_form", model, key, functools.partial(_volume_form, self.rows, self.offset, faces)
                )
                self.evaluators[n] = ("form", form)
                continue
            index, one = restricted_evaluator([n], model.template, soles)
            sub = rows.reshape(len(rows), n_vert, 3)[:, index]
            self.evaluators[n] = (
                "sub",
                (jnp.asarray(sub, dt), jnp.asarray(offset0.reshape(n_vert, 3)[index], dt), one),
            )

    def value(self, x, name):
        """A measurement of the body v(x)."""
        kind, data = self.evaluators[name]
        if kind == "form":
            yt = jnp.concatenate([x, jnp.ones((1,), x.dtype)])
            return DEFAULT_DENSITY * jnp.einsum("pqr,p,q,r->", data, yt, yt, yt)
        sub, base, one = data
        return one(base + jnp.tensordot(x, sub, axes=1), self.density)[0]

    def value_and_gradient(self, x, name):
        """A measurement of the body v(x) and its gradient w.r.t. x (one reverse pass)."""
        kind, data = self.evaluators[name]
        if kind == "form":
            return jax.value_and_grad(self.value)(x, name)
        sub, base, one = data
        v_sub = base + jnp.tensordot(x, sub, axes=1)
        val, g = jax.value_and_grad(lambda u: one(u, self.density)[0])(v_sub)
        return val, jnp.tensordot(sub, g, axes=([1, 2], [0, 1]))

    def values_and_gradients(self, x, which):
        pairs = [self.value_and_gradient(x, n) for n in which]
        return jnp.stack([p[0] for p in pairs]), jnp.stack([p[1] for p in pairs])

    def full_body(self, x):
        """The whole body v(x), standing on y = 0 as :meth:`SpringModel.generate` puts it."""
        v = (self.offset + x @ self.rows).reshape(self.n_vert, 3)
        return v.at[:, 1].add(-jnp.min(v[self.soles, 1]))

    def measured_targets(self):
        """x ↦ the targets' values, with a custom VJP: the forward pass of a linearisation
        computes their Jacobian once (one backward pass per target, through that measurement
        alone) and the backward rule is a matrix product. optimistix builds the least-squares
        Jacobian from one VJP per residual row, and most rows are prior terms."""
        # Jitted, the several traces optimistix makes of the residual (closure conversion,
        # shapes, the loop body) share one jaxpr of the measurements.
        targets_vg = jax.jit(lambda x: self.values_and_gradients(x, self.names))
        # The primal is traced once more than the forward rule (optimistix's closure conversion
        # traces the residual outside the solve's context), so it is the cheaper values-only trace.
        targets_only = jax.jit(lambda x: jnp.stack([self.value(x, n) for n in self.names]))

        @jax.custom_vjp
        def measured(x):
            return targets_only(x)

        measured.defvjp(targets_vg, lambda jac, ct: (ct @ jac,))
        return measured

    def residual_fn(self):
        """r(x; target, τ) of the module docstring, with the measured values as aux (the solution
        carries them at its x, so the result needs no second evaluation)."""
        measured = self.measured_targets()

        def residual(x, args):
            target, tol = args
            values = measured(x)
            return jnp.concatenate([(values - target) / tol, x * self.sqrt_w]), values

        return residual

    def solve(self, residual, target, tol):
        """One person's fit: (vertices, f, b, achieved, success, steps, ‖z‖, x, J)."""
        dt = self.settings.dtype
        x0 = jnp.zeros(self.n_par + self.settings.n_residual, dt)
        target, tol = target.astype(dt), tol.astype(dt)
        sol = optx.least_squares(
            residual,
            self.settings.solver,
            x0,
            args=(target, tol),
            has_aux=True,
            max_steps=self.settings.max_steps,
            throw=False,
            options={"jac": "bwd"},
        )
        x = sol.value
        f = self.fbar + self.chol @ x[: self.n_par]
        ok = sol.result == optx.RESULTS.successful
        b = x[self.n_par :] * self.sigma_b
        r = jnp.zeros((0, x.size), dt)
        if self.factor:
            jac = last_jacobian(sol)
            if jac is None:  # a solver that keeps no Jacobian of its last step
                jac = jax.jacrev(lambda y: residual(y, (target, tol))[0])(x)
            r = self.triangular_factor(jac)
        # sol.aux: the values the solve measured at x, measure() of the returned body to rounding.
        return self.full_body(x), f, b, sol.aux, ok, sol.stats["num_steps"], jnp.linalg.norm(x[: self.n_par]), x, r

    def triangular_factor(self, jac):
        """R of J = QR, with the residual directions' prior rows rescaled to the uncertainties'
        prior (module docstring): (n_x, n_x) whatever the number of targets, so the predictions
        that use it (:class:`_Spread`) are one program for every target set.

        JᵀJ ⪰ w·I (the prior rows), so it is invertible, but in float32 its condition (~1e5:
        targets weigh 1/τ = 1000/m) makes a pseudo-inverse drop the prior's eigenvalues as
        noise; R has the square root of that condition.
        """
        k_res = self.settings.n_residual
        jac = jac.at[jac.shape[0] - k_res :].multiply(self.b_rows_scale[:, None])
        return jnp.linalg.qr(jac, mode="r")


def _programs(model: SpringModel, names: tuple, settings: _Settings, factor: bool) -> _Programs:
    """The compiled solve programs of one :class:`_FitProblem`.

    A chunk of people is solved one after another (``lax.map``) on a CPU, and vmapped on an
    accelerator: a vmapped solve steps until its slowest person has converged, which on a
    CPU costs more than it saves.
    """
    problem = _FitProblem(model, names, settings, factor=factor)
    residual = problem.residual_fn()
    core = jax.jit(lambda target, tol: problem.solve(residual, target, tol))
    size = None if jax.default_backend() == "cpu" else _CHUNK
    return _Programs(
        core=core,
        one=jax.jit(lambda t, tol: _batch_of_one(*core(t[0], tol))),
        chunk=jax.jit(lambda t, tol: jax.lax.map(lambda ti: core(ti, tol), t, batch_size=size)),
        max_steps=settings.max_steps,
    )


def _batch_of_one(*outs):
    return jax.tree_util.tree_map(lambda y: y[None], outs)


class _Spread(NamedTuple):
    """The compiled predictions of a set of measurements with their uncertainties, over a
    leading batch axis: ``one`` (a batch of one) and ``chunk`` (:data:`_CHUNK` people)."""

    one: Callable
    chunk: Callable


def _spread_programs(model: SpringModel, spread: tuple, settings: _Settings) -> _Spread:
    """The predictions of ``spread`` at a solution x and their Gauss–Newton sd
    σ_u = ‖R⁻ᵀ g_u‖, with R from :meth:`_FitProblem.triangular_factor` and g_u = ∂u/∂x.

    They depend on the model, the affine body v(x) and ``spread`` only, not on the targets:
    every target set shares one program (the targets' own entries are computed and dropped).
    Tracing and compiling the values and gradients of the tape-measure set is the larger part
    of a first fit, so this is what makes a new target set cheap. The predictions go one
    person after another on a CPU: vmapped, each section's ``lax.cond`` between slot counts
    runs both branches.
    """
    problem = _FitProblem(model, spread, settings)

    def one_person(x, r):
        pred, g = problem.values_and_gradients(x, spread)
        sd = jnp.linalg.norm(jax.scipy.linalg.solve_triangular(r, g.T, trans="T", lower=False), axis=0)
        return pred, sd

    size = None if jax.default_backend() == "cpu" else _CHUNK
    return _Spread(
        one=jax.jit(lambda x, r: _batch_of_one(*one_person(x[0], r[0]))),
        chunk=jax.jit(lambda x, r: jax.lax.map(lambda a: one_person(*a), (x, r), batch_size=size)),
    )
