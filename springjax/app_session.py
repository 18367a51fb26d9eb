"""What the browser page (:mod:`springjax.app`) does, without the page: one visitor's body.

A :class:`Session` holds the body a visitor is looking at and every operation of the page, so
that each is a plain function of plain values, tested without a browser:

* the body is ``generate(f, mapping) + extra``, posed by a preset: f the 23 semantic parameters
  (the sliders), ``extra`` what ``generate(f)`` leaves of the last fitted body (zero after a reset or
  before any fit), the pose one of :data:`springjax.pose.EXAMPLE_POSES` applied by linear blend
  skinning (:func:`springjax.pose.lbs`);
* :meth:`Session.fit` fits the body to the tape measures a visitor typed
  (:func:`springjax.fit_measurements`), after :func:`parse_field` has read each field;
* :meth:`Session.colours` maps each vertex's displacement ‖v_i − r_i‖ from a reference body r
  (the mean body, or the body before the last edit) to a colour;
* :meth:`Session.download` gives the body as OBJ, PLY or rigged GLB bytes, or its measurements
  as JSON.

Every error a visitor can cause is an :class:`~springjax.errors.InputError` whose message is
written for the page; a field's error names its field (:class:`FieldError`).
"""

import dataclasses
import io
import json
import math
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from . import meshfiles
from . import pose as posing
from ._typing import AnyArray
from .errors import InputError
from .export import write_glb
from .fitting import FitResult, fit_measurements
from .measurements import MEASUREMENTS, check_one_name_per_quantity, measure, resolve_names
from .model import SpringModel
from .skeleton import skeleton_for
from .units import PLAUSIBLE, parse_quantity

__all__ = [
    "FIT_FIELDS",
    "LENGTH_UNITS",
    "MASS_UNITS",
    "POSES",
    "TAPE_ERRORS",
    "FieldError",
    "FitView",
    "Session",
    "parse_field",
]

# The page's tape-measure fields: (name, label), in the order a tailor takes them.
FIT_FIELDS: tuple[tuple[str, str], ...] = (
    ("stature", "Stature"),
    ("chest", "Chest / bust"),
    ("underbust", "Underbust"),
    ("waist", "Natural waist"),
    ("hips", "Hip"),
    ("neck", "Neck"),
    ("upper_arm", "Upper arm"),
    ("wrist", "Wrist"),
    ("thigh", "Thigh"),
    ("calf", "Calf"),
    ("ankle", "Ankle"),
    ("inseam", "Inside leg"),
    ("arm_length", "Arm length"),
    ("weight", "Weight"),
)
LENGTH_UNITS = {"cm": 0.01, "in": 0.0254}
MASS_UNITS = {"kg": 1.0, "lb": 0.45359237}
POSES = {"A-pose": "a_pose", "T-pose": "t_pose", "Arms down": "arms_down"}
# How far the typed tapes may be off: a fit's tolerance for every length target (None: the 1 mm
# default, exact targets). Tapes taken by hand are off by millimetres, and a fit that takes them
# as exact bends the body to meet their errors (springjax.fitting's module docstring).
TAPE_ERRORS = {"exact (1 mm)": None, "by hand (5 mm)": 0.005, "by hand, roughly (10 mm)": 0.01}
# A body part's colour on the page, and the ramp of the displacement colour map (blue: still,
# through white, to red: moved by COLOUR_SCALE metres or more).
SKIN = (200, 170, 150)
COLOUR_SCALE = 0.02


@eqx.filter_jit
def generate(model: SpringModel, parameters: AnyArray, mapping: str) -> jax.Array:
    """``model.generate(parameters, mapping=mapping)`` compiled as one program (the model's arrays
    are its arguments, ``mapping`` static): op by op, its dispatch costs 20 times its work."""
    return model.generate(parameters, mapping=mapping)


class FieldError(InputError):
    """A value a visitor typed that cannot be used, with the field it was typed in."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


def parse_field(name: str, text: str, unit: str) -> float | None:
    """The value of field ``name`` in metres or kilograms, or ``None`` where it is empty.

    ``text`` is a number in ``unit`` (``"cm"``, ``"in"``, ``"kg"`` or ``"lb"``), or a number
    with its own unit (``"5ft"`` is not one; ``"70in"``, ``"1.78m"``, ``"160lb"`` are). The
    value must be positive and plausible for a human body (:data:`springjax.units.PLAUSIBLE`).

    Raises:
        FieldError: text that is not a number, a unit of the wrong kind, or an implausible value.

    >>> parse_field("stature", "178", "cm")
    1.78
    >>> parse_field("weight", "", "kg") is None
    True
    """
    kind = MEASUREMENTS[resolve_names(name)[0]].unit
    t = text.strip()
    if not t:
        return None
    factors = MASS_UNITS if kind == "kg" else LENGTH_UNITS
    try:
        value = float(t) * factors[unit]
    except ValueError:
        try:
            value, got = parse_quantity(t)
        except ValueError:
            raise FieldError(name, f"{t!r} is not a number (e.g. {'72' if kind == 'kg' else '178'})") from None
        if got != kind:
            raise FieldError(name, f"{t!r} is a {'mass' if got == 'kg' else 'length'}: give a "
                             f"{'mass' if kind == 'kg' else 'length'}") from None  # fmt: skip
    except KeyError:
        raise FieldError(name, f"unknown unit {unit!r}; use one of {', '.join(factors)}") from None
    if not math.isfinite(value) or value <= 0:
        raise FieldError(name, f"must be a positive number, got {t!r}")
    lo, hi = PLAUSIBLE[kind]
    if not lo <= value <= hi:
        shown = f"{lo:g}–{hi:g} kg" if kind == "kg" else f"{100 * lo:g}–{100 * hi:g} cm"
        raise FieldError(name, f"{t} {unit} is not a plausible human measurement (expected {shown})")
    return value


@dataclasses.dataclass(frozen=True)
class FitView:
    """A fit as the page shows it: one row per target and per predicted measurement.

    ``rows``: (name, target, achieved, error, missed) in metres / kilograms; ``predicted``:
    (name, value, sd); ``warnings``: sentences for a fit that did not converge or lies beyond the
    training population, never shown as success.
    """

    rows: tuple[tuple[str, float, float, float, bool], ...]
    predicted: tuple[tuple[str, float, float], ...]
    warnings: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """Every target met, the solver converged and the body is plausible."""
        return not self.warnings and not any(r[4] for r in self.rows)


def _view(result: FitResult, targets: Mapping[str, float], tolerance: float | None = None) -> FitView:
    rows = tuple(
        (
            name,
            float(targets[name]),
            float(result.achieved[name]),
            float(result.residuals[name]),
            bool(result.missed[name]),
        )
        for name in targets
    )
    predicted = tuple((n, float(result.predicted[n]), float(result.uncertainty[n])) for n in result.predicted)
    warnings = []
    if any(r[4] for r in rows):
        missed = ", ".join(r[0] for r in rows if r[4])
        warnings.append(f"not every target could be met ({missed}): these targets do not fit one body together")
    if not bool(result.success):
        warnings.append(f"the fit did not converge: {result.message}")
    if bool(result.implausible):
        warnings.append(
            f"this body lies beyond the training population ({float(result.prior_distance):.1f} sd from its "
            "mean): its shape is the model's extrapolation"
        )
    if result.may_be_tape_error(tolerance):
        warnings.append(
            "if these tapes were taken by hand, choose their Tape error (e.g. 5 mm): taken as exact, their "
            "errors bend the body"
        )
    return FitView(rows, predicted, tuple(warnings))


class Session:
    """One visitor's body and the page's operations on it (see the module docstring).

    Thread-safe: the page's callbacks run on the server's threads, one lock per session.

    Args:
        model: a trained :class:`~springjax.model.SpringModel`.

    Example::

        s = Session(sj.load_default_model())
        view = s.fit({"stature": 1.78, "chest": 1.0})
        s.set_parameter("calf_circumference", 0.40)
        name, data = s.download("obj")
    """

    def __init__(self, model: SpringModel):
        self.model = model
        self.names = tuple(model.parameter_names)
        f = np.asarray(model.mean_parameters, np.float64)
        sd = np.sqrt(np.diag(np.asarray(model.cov_parameters, np.float64)))
        self.ranges = {n: (float(f[i] - 4 * sd[i]), float(f[i] + 4 * sd[i])) for i, n in enumerate(self.names)}
        self.mapping = "local"
        self.pose_name = "A-pose"
        self.skeleton = skeleton_for(model.template)
        self.lock = threading.RLock()
        self.last_fit: FitView | None = None
        self.reset()

    # The body -------------------------------------------------------------------------------

    def reset(self) -> np.ndarray:
        """Back to the mean body (no fit, the chosen mapping and pose kept); the new vertices."""
        with self.lock:
            self.parameters = np.asarray(self.model.mean_parameters, np.float64).copy()
            self.extra = np.zeros((self.model.template.n_vertices, 3))
            self.last_fit = None
            self._edit_key: object = None
            self.vertices = self._body()
            self.before = self.vertices
            return self.vertices

    def _rest(self, parameters: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
        v = np.asarray(generate(self.model, parameters.astype(np.float32), self.mapping), np.float64)
        return v if extra is None else v + extra

    def _posed(self, rest: np.ndarray) -> np.ndarray:
        if self.pose_name == "A-pose":
            return rest
        theta = posing.example_pose(POSES[self.pose_name], self.model.template.part_names)
        return np.asarray(posing.lbs(self.skeleton, rest.astype(np.float32), theta.astype(np.float32)), np.float64)

    def _body(self) -> np.ndarray:
        return self._posed(self._rest(self.parameters, self.extra))

    def _edit(self, key: object = None) -> np.ndarray:
        """Regenerate the body; ``key`` names the edit, and the steps of one slider's drag
        (one key, again and again) are one edit: the body before it stays the reference."""
        if key is None or key != self._edit_key:
            self.before = self.vertices
        self._edit_key = key
        self.vertices = self._body()
        return self.vertices

    def set_parameter(self, name: str, value: float) -> np.ndarray:
        """Set one semantic parameter (metres, kg) and regenerate; the new vertices. Setting
        the same parameter again continues the same edit (a slider being dragged).

        Raises:
            InputError: an unknown name, or a value beyond ±4 sd of the training population.
        """
        with self.lock:
            canon = resolve_names(name)[0]
            if canon not in self.names:
                raise InputError(f"{name!r} is not a semantic parameter of this model")
            lo, hi = self.ranges[canon]
            if not (math.isfinite(value) and lo <= value <= hi):
                raise InputError(f"{canon} must lie in [{lo:.3f}, {hi:.3f}] (±4 sd of the population), got {value}")
            self.parameters[self.names.index(canon)] = value
            return self._edit(canon)

    def set_mapping(self, mapping: str) -> np.ndarray:
        """``"local"`` (the paper's local mapping) or ``"global"``; the new vertices."""
        if mapping not in ("local", "global"):
            raise InputError(f"mapping is 'local' or 'global', got {mapping!r}")
        with self.lock:
            self.mapping = mapping
            return self._edit()

    def set_pose(self, name: str) -> np.ndarray:
        """One of :data:`POSES`; the new vertices."""
        if name not in POSES:
            raise InputError(f"unknown pose {name!r}; one of {', '.join(POSES)}")
        with self.lock:
            self.pose_name = name
            return self._edit()

    # Fitting --------------------------------------------------------------------------------

    def read_fields(self, texts: Mapping[str, str], length_unit: str, mass_unit: str) -> dict[str, float]:
        """``{name: value}`` in metres / kg of the non-empty fields.

        Raises:
            FieldError: the first field that cannot be read (:func:`parse_field`), or the
                second of two names for one quantity.
            InputError: no field given.
        """
        out = {}
        for name, text in texts.items():
            unit = mass_unit if MEASUREMENTS[resolve_names(name)[0]].unit == "kg" else length_unit
            value = parse_field(name, text, unit)
            if value is not None:
                self._check_typical(name, value, unit)
                out[name] = value
        if not out:
            raise InputError("enter at least one measurement, e.g. a stature of 178 cm")
        try:
            check_one_name_per_quantity(list(out))
        except InputError as err:  # the later of the two names is the one to correct
            raise FieldError(list(out)[-1], str(err)) from None
        return out

    def _check_typical(self, name: str, value: float, unit: str) -> None:
        """Reject a value far beyond the training population: more than the width of its
        1st–99th percentile range beyond either end (the model cannot make such a body)."""
        canon = resolve_names(name)[0]
        where = list(self.model.info["range_names"])
        if canon not in where:
            return
        lo, hi = (float(x) for x in np.asarray(self.model.range_measurements, np.float64)[:, where.index(canon)])
        width = hi - lo
        if lo - width <= value <= hi + width:
            return
        factor = (MASS_UNITS | LENGTH_UNITS)[unit]
        raise FieldError(
            name,
            f"{value / factor:.4g} {unit} is far outside the bodies this model was trained on "
            f"(1st–99th percentile {lo / factor:.4g}–{hi / factor:.4g} {unit})",
        )

    def fit(self, targets: Mapping[str, float], tolerance: float | None = None) -> FitView:
        """Fit the body to ``targets`` (metres, kg) and show it; the fit as the page shows it.
        ``tolerance`` (metres) is every length target's, for tapes taken by hand (:data:`TAPE_ERRORS`);
        ``None``: the fit's default, 1 mm."""
        with self.lock:
            canon = {resolve_names(n)[0]: float(v) for n, v in targets.items()}
            result = fit_measurements(self.model, canon, mapping=self.mapping, tolerances=tolerance)
            # The sliders show the fitted body's own semantic parameters (what the fit's
            # parameters and residual PCA directions make of it), and the rest of its shape is
            # kept as a displacement, so an edit reshapes this body (as model.reshape does).
            fitted = np.asarray(result.vertices, np.float64)
            self.parameters = np.asarray(self.model.measure(fitted.astype(np.float32)), np.float64)
            self.extra = fitted - self._rest(self.parameters)
            view = _view(result, canon, tolerance)
            self.last_fit = view
            self._edit()
            return view

    # What the page shows and sends ----------------------------------------------------------

    def colours(self, reference: str) -> np.ndarray:
        """(V, 3) uint8 vertex colours: the skin colour for ``"none"``, else the displacement
        ‖(v_i − r_i) − t‖ from r = the mean body (``"mean"``, in the same pose and mapping) or the
        body before the last edit (``"last edit"``), blue (0) through white to red (≥ 2 cm);
        t = mean_i (v_i − r_i) removes the shift of the whole body (an edit that lengthens a leg
        lifts the body standing on the floor), which is not a change of its shape."""
        with self.lock:
            if reference == "none":
                return np.broadcast_to(np.asarray(SKIN, np.uint8), self.vertices.shape).copy()
            if reference == "mean":
                ref = self._posed(self._rest(np.asarray(self.model.mean_parameters, np.float64)))
            elif reference == "last edit":
                ref = self.before
            else:
                raise InputError(f"colour by 'none', 'mean' or 'last edit', got {reference!r}")
            moved = self.vertices - ref
            # A shift of the whole body (back onto the floor) is not a change of its shape.
            moved = moved - moved.mean(axis=0)
            d = np.clip(np.linalg.norm(moved, axis=1) / COLOUR_SCALE, 0.0, 1.0)
            return _ramp(d)

    def download(self, kind: str) -> tuple[str, bytes]:
        """``(file name, bytes)`` of the body as ``"obj"``, ``"ply"`` or rigged ``"glb"``, or of
        its measurements as ``"json"`` (the semantic parameters, every tape measure, the last fit)."""
        with self.lock:
            faces = self.model.template.faces
            if kind in ("obj", "ply"):
                with tempfile.TemporaryDirectory() as tmp:
                    path = meshfiles.write_mesh(Path(tmp) / f"body.{kind}", self.vertices, faces)
                    return path.name, path.read_bytes()
            if kind == "glb":
                theta = posing.example_pose(POSES[self.pose_name], self.model.template.part_names)
                with tempfile.TemporaryDirectory() as tmp:
                    rest = self._rest(self.parameters, self.extra)
                    path = write_glb(Path(tmp) / "body.glb", rest, faces, self.skeleton, theta)
                    return path.name, path.read_bytes()
            if kind == "json":
                return "measurements.json", self._json().encode()
            raise InputError(f"download 'obj', 'ply', 'glb' or 'json', got {kind!r}")

    def _json(self) -> str:
        rest = self._rest(self.parameters, self.extra)
        tape = measure(rest.astype(np.float32), template=self.model.template, on_undefined="ignore")
        doc: dict = {
            "units": "metres and kilograms",
            "mapping": self.mapping,
            "pose": POSES[self.pose_name],
            "semantic_parameters": {n: float(x) for n, x in zip(self.names, self.parameters, strict=True)},
            "measurements": {n: (None if not np.isfinite(x) else float(x)) for n, x in tape.items()},
        }
        if (view := self.last_fit) is not None:
            doc["fit"] = {
                "targets": [
                    {"name": r[0], "target": r[1], "achieved": r[2], "error": r[3], "missed": r[4]} for r in view.rows
                ],
                "predicted": [{"name": p[0], "value": p[1], "sd": p[2]} for p in view.predicted],
                "warnings": list(view.warnings),
            }
        buf = io.StringIO()
        json.dump(doc, buf, indent=1)
        return buf.getvalue()


def _ramp(d: np.ndarray) -> np.ndarray:
    """(N,) in [0, 1] → (N, 3) uint8: blue (0) → white (0.5) → red (1)."""
    blue, white, red = np.array([40, 80, 220.0]), np.array([245, 245, 245.0]), np.array([215, 40, 40.0])
    lo = np.clip(2 * d, 0, 1)[:, None]
    hi = np.clip(2 * d - 1, 0, 1)[:, None]
    rgb = np.where(d[:, None] < 0.5, blue + lo * (white - blue), white + hi * (red - white))
    return np.round(rgb).astype(np.uint8)
