"""The boundary layer: what every public function and command checks about what it is given.

A wrong argument is found here, before any set-up or compile, and raised as an
:class:`~springjax.errors.InputError` (a ``ValueError``) whose message names the argument,
says what was expected and what was given, and how to fix it. One module holds the checks so
that one kind of input (a body's vertices, a count, a weight, a name among options) is
checked, and worded, the same way wherever it enters.

Bodies in correspondence with the template (:func:`bodies`) are checked for their shape,
dtype, finiteness, unit and orientation. Orientation matters because the measurements are
defined in the template's frame: the body stands along +y, faces +z, its left side is at +x.
Three landmark vectors tell the frame: up u = top of head − mid-heels, side s = left
trochanter − right trochanter, front w = front waist − back waist. The body is

- upright where ∠(u, +y) < 45°,
- mirrored (left and right swapped, a negative volume) where det[s, u, w] < 0 (the
  template's is positive), and
- turned about its up axis where ∠(s, +x) > 60°.

Inside a caller's ``jit`` (traced values) only the static checks (shape, dtype) run.

The measurements are also defined in the template's standing pose, so :func:`posture_problem`
tells a body whose limbs stand otherwise (sitting, walking, arms raised or hanging). Each limb
segment s (trochanter → lateral knee, lateral knee → lateral malleolus, acromion → radiale,
radiale → stylion, left and right) is compared with the template's s₀: the body is posed where
∠(s, s₀) > :data:`POSE_LIMIT` for any segment. Shape alone turns these segments too (a heavier
thigh or arm moves its landmarks): by at most 11.7° over 300 population bodies, 48 each of the
sampler's heaviest, thinnest, tallest and shortest, and 500 bodies of the default model 4 sd
from its mean. The example poses of :mod:`springjax.pose` turn one by 25–98°. The test is
coarse: a stance a few degrees off the template's (legs a little apart) passes it and still moves
the leg lengths by centimetres.
"""

import math
import numbers
from collections.abc import Sequence

import jax
import numpy as np

from ._limits import SETUPS
from .errors import InputError
from .units import body_height_hint

__all__ = [
    "POSE_LIMIT",
    "bodies",
    "body_values",
    "choice",
    "name_list",
    "number",
    "orientation_problem",
    "posture_problem",
]

Z_UP_FIX = "a Z-up body becomes Y-up with v[..., [0, 2, 1]] * [1, 1, -1]"

POSE_LIMIT = 20.0  # degrees: a limb segment turned further from the template's is posed (module docstring)
_SEGMENTS = {
    f"{side} {what}": (f"{a}_{s}", f"{b}_{s}")
    for s, side in (("l", "left"), ("r", "right"))
    for what, a, b in (
        ("thigh", "trochanter", "knee_lateral"),
        ("lower leg", "knee_lateral", "lateral_malleolus"),
        ("upper arm", "acromion", "radiale"),
        ("forearm", "radiale", "stylion"),
    )
}


def number(
    value: object,
    name: str,
    *,
    low: int | float | None = None,
    high: int | float | None = None,
    low_open: bool = False,
    integer: bool = False,
    hint: str = "",
) -> int | float:
    """``value`` as a float (an int where ``integer``), if it is a finite number in range.

    The range is ``low ≤ value ≤ high`` (``low < value`` where ``low_open``); either end may
    be ``None``. Booleans are not numbers here (``True`` is not a step count).

    Raises:
        InputError: naming ``name``, the range and the value given, with ``hint`` appended.

    >>> number(3, "max_steps", low=1, integer=True)
    3
    >>> number(float("nan"), "prior_weight", low=0, low_open=True)
    Traceback (most recent call last):
    ...
    springjax.errors.InputError: prior_weight must be a finite number > 0, got nan
    """
    kind = "an integer" if integer else "a finite number"
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        bounds.append(f"<= {high:g}")
    want = f"{name} must be {kind}{' ' + ' and '.join(bounds) if bounds else ''}"
    ok_type = isinstance(value, numbers.Integral if integer else numbers.Real) and not isinstance(value, bool)
    if not ok_type and isinstance(value, np.ndarray | jax.Array) and np.shape(value) == ():
        arr = np.asarray(value)
        ok_type = np.issubdtype(arr.dtype, np.integer if integer else np.number) and arr.dtype != bool
        value = arr.item()
    if not ok_type:
        raise InputError(f"{want}, got {value!r} ({type(value).__name__}){hint}")
    out = int(value) if integer else float(value)  # type: ignore[arg-type, call-overload]
    if not math.isfinite(out):
        raise InputError(f"{want}, got {out!r}{hint}")
    too_low = low is not None and (out <= low if low_open else out < low)
    if too_low or (high is not None and out > high):
        raise InputError(f"{want}, got {value!r}{hint}")
    return out


def choice(value: object, name: str, options: Sequence[str]) -> str:
    """``value`` if it is one of ``options``, else an :class:`InputError` listing them.

    >>> choice("local", "mapping", ("local", "global"))
    'local'
    """
    if not isinstance(value, str) or value not in options:
        listed = ", ".join(repr(o) for o in options)
        raise InputError(f"{name} must be one of {listed}, got {value!r}")
    return value


def name_list(value: object, name: str = "names") -> tuple[str, ...] | None:
    """A name or a sequence of names as a tuple of strings (``None`` stays ``None``).

    A lone string is one name, not its letters: ``"waist"`` gives ``("waist",)``.

    >>> name_list("waist"), name_list(["stature", "chest"])
    (('waist',), ('stature', 'chest'))
    """
    if value is None:
        return None
    if isinstance(value, str):
        return (value,)
    if isinstance(value, Sequence | set | frozenset | tuple) and all(isinstance(n, str) for n in value):
        return tuple(value)
    raise InputError(f"{name} must be a name or a list of names (strings), got {value!r}")


def _dtype_problem(dtype: np.dtype) -> str:
    if dtype == np.float16:
        return "float16, whose 3 significant digits put a 1.7 m body's vertices on a 1 mm grid; use float32 or float64"
    if not np.issubdtype(dtype, np.floating):
        return f"{dtype}, not floating point (metres as float32 or float64)"
    return ""


def orientation_problem(vertices: np.ndarray, landmarks: dict[str, int]) -> tuple[int, str] | None:
    """The first body of ``vertices`` (N, V, 3) that is not upright in the template's frame, and
    what is wrong with it, or ``None`` (see the module docstring for the three tests)."""
    names = ("top_of_head", "heel_l", "heel_r", "trochanter_l", "trochanter_r", "front_waist", "back_waist")
    # Only the landmarks' rows, in float64: not a copy of every body.
    rows = np.asarray(vertices)[:, [landmarks[n] for n in names]].astype(np.float64)
    v = dict(zip(names, np.moveaxis(rows, 1, 0), strict=True))
    up = v["top_of_head"] - 0.5 * (v["heel_l"] + v["heel_r"])
    side = v["trochanter_l"] - v["trochanter_r"]
    front = v["front_waist"] - v["back_waist"]
    nu, ns = np.linalg.norm(up, axis=1), np.linalg.norm(side, axis=1)
    tiny = (nu < 1e-9) | (ns < 1e-9)
    cos_up = up[:, 1] / np.maximum(nu, 1e-300)
    cos_side = side[:, 0] / np.maximum(ns, 1e-300)
    hand = np.linalg.det(np.stack([side, up, front], axis=-1))
    for i in range(len(up)):
        if tiny[i]:
            return i, "is collapsed (its head, heels and hips coincide)"
        if cos_up[i] < math.cos(math.radians(45)):
            axis = int(np.argmax(np.abs(up[i])))
            along = ("-" if up[i, axis] < 0 else "+") + "xyz"[axis]
            return i, f"stands along {along} (head above the heels that way), not +y; {Z_UP_FIX}"
        if hand[i] < 0:
            return (
                i,
                "is mirrored (left and right swapped, so its volume is negative); flip it back, e.g. v * [-1, 1, 1]",
            )
        if cos_side[i] < math.cos(math.radians(60)):
            deg = math.degrees(math.atan2(-side[i, 2], side[i, 0]))
            deg = 180.0 if deg < -179.5 else deg
            return i, f"is turned {deg:.0f}° about its up axis (it should face +z, its left side at +x); turn it back"
    return None


def posture_problem(vertices: np.ndarray, template) -> tuple[int, str, float] | None:
    """The first body of ``vertices`` (N, V, 3) that is posed, with the limb segment furthest
    from the template's and its angle in degrees, or ``None``: a segment s of the body is turned
    by ∠(s, s₀) = arccos(s·ŝ₀ / ‖s‖) from the template's s₀ (module docstring), and the body is
    posed where one exceeds :data:`POSE_LIMIT`. Reads only the landmarks' rows."""
    index, a, b, rest = _segments(template)
    rows = np.asarray(vertices)[:, index].astype(np.float64)
    seg = rows[:, b] - rows[:, a]  # (N, S, 3)
    cos = np.einsum("nsk,sk->ns", seg, rest) / np.maximum(np.linalg.norm(seg, axis=-1), 1e-300)
    posed = np.flatnonzero(cos.min(axis=1) < _COS_LIMIT)
    if not len(posed):
        return None
    i = int(posed[0])
    k = int(np.argmin(cos[i]))
    return i, list(_SEGMENTS)[k], float(np.degrees(np.arccos(np.clip(cos[i, k], -1.0, 1.0))))


_COS_LIMIT = math.cos(math.radians(POSE_LIMIT))


def _segments(template) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(the landmarks' vertex rows, each segment's two ends among them, the template's unit
    segments ŝ₀ (S, 3)), kept per template in :data:`~springjax._limits.SETUPS`: a one-body
    call checks its posture in a few array operations."""

    def build() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        names = sorted({n for pair in _SEGMENTS.values() for n in pair})
        at = {n: i for i, n in enumerate(names)}
        index = np.asarray([template.landmarks[n] for n in names])
        a, b = (np.asarray([at[pair[k]] for pair in _SEGMENTS.values()]) for k in (0, 1))
        rest = np.asarray(template.vertices, np.float64)[index]
        rest = rest[b] - rest[a]
        return index, a, b, rest / np.linalg.norm(rest, axis=-1, keepdims=True)

    return SETUPS.get("indices", template, "posture", build)


def bodies(vertices: object, template, *, name: str = "vertices", upright: bool = True, values: bool = True) -> None:
    """Check bodies ``vertices`` (…, V, 3) in correspondence with ``template``, in metres.

    Shape and dtype always; where the values are concrete and ``values`` is true, also what
    :func:`body_values` checks. A caller that dispatches a program on the bodies can check the
    shape first and their values while the program runs (``values=False``, then
    :func:`body_values` before it reads the result).

    Raises:
        InputError: naming ``name``, what is wrong and the fix.
    """
    shape = vertices.shape if isinstance(vertices, jax.Array | np.ndarray) else np.shape(vertices)  # type: ignore[call-overload]
    if vertices is None or len(shape) < 2 or tuple(shape[-2:]) != (template.n_vertices, 3):
        got = "None" if vertices is None else f"shape {tuple(shape)} ({type(vertices).__name__})"
        raise InputError(f"{name} must have shape (..., {template.n_vertices}, 3) to match the template, got {got}")
    dtype = vertices.dtype if hasattr(vertices, "dtype") else np.asarray(vertices).dtype
    problem = _dtype_problem(np.dtype(dtype))
    if problem:
        raise InputError(f"{name} are {problem}")
    if values and not isinstance(vertices, jax.core.Tracer):
        body_values(vertices, template, name=name, upright=upright)


def body_values(vertices: object, template, *, name: str = "vertices", upright: bool = True) -> None:
    """Check concrete bodies ``vertices`` (…, V, 3) of the template's shape (:func:`bodies`
    checked it): finite, in metres (a height of 0.3–3 m) and, with ``upright``, upright in the
    template's frame (module docstring).

    Raises:
        InputError: naming ``name``, what is wrong and the fix.
    """
    v = np.asarray(vertices).reshape(-1, template.n_vertices, 3)
    # One pass for the common case: a sum is finite only if every value is (or it overflows,
    # which the exact test below then settles).
    if not np.isfinite(np.sum(v)) and not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(axis=(1, 2))).sum())
        raise InputError(f"{name} contain NaN or Inf values ({bad} of {len(v)} bodies)")
    if len(v) == 0:
        return
    if upright:
        found = orientation_problem(v, template.landmarks)
        if found is not None:
            i, what = found
            where = f" (body {i})" if len(v) > 1 else ""
            raise InputError(
                f"the body in {name}{where} {what}. (A registered scan's result.rest_vertices is upright.)"
            )
    height = v[..., 1].max(axis=-1) - v[..., 1].min(axis=-1)
    if (height > 3.0).any() or (height < 0.3).any():
        tall = float(np.ravel(height)[np.argmax(np.abs(np.log(np.maximum(np.ravel(height), 1e-300) / 1.7)))])
        raise InputError(
            f"a body in {name} is {tall:g} tall, which looks like the wrong unit{body_height_hint(tall)}; "
            "expected metres"
        )
