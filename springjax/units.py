"""Units: springjax computes in metres and kilograms; this module is the one place that
converts what people write, and that tells a wrong unit from a body.

Used by :func:`springjax.measure` (bodies whose height says millimetres), the fit's target
checks, ``register(units=…)`` and the command line's ``178cm`` / ``72kg`` / ``+5cm`` values.
"""

import math

__all__ = [
    "LENGTH_UNITS",
    "MASS_UNITS",
    "PLAUSIBLE",
    "body_height_hint",
    "from_si",
    "length_factor",
    "parse_quantity",
    "unit_hint",
]

# Metres per unit, and kilograms per unit.
LENGTH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
MASS_UNITS = {"kg": 1.0, "lb": 0.45359237}

# What a human body's measurements can be, in metres / kilograms: a tape measure from a
# wrist (~0.02 m) to a tall person's stature, a weight from a child to the heaviest adults.
PLAUSIBLE = {"m": (0.02, 2.6), "kg": (15.0, 350.0)}


def length_factor(unit: str) -> float:
    """Metres per ``unit`` (``"m"``, ``"cm"``, ``"mm"``, ``"in"``).

    >>> length_factor("cm")
    0.01
    """
    if unit not in LENGTH_UNITS:
        raise ValueError(f"units must be one of {sorted(LENGTH_UNITS)}, got {unit!r}")
    return LENGTH_UNITS[unit]


def from_si(value: float, unit: str) -> float:
    """``value`` in metres (or kilograms) expressed in ``unit``.

    >>> round(from_si(1.78, "cm"), 6)
    178.0
    """
    factor = MASS_UNITS.get(unit) or length_factor(unit)
    return value / factor


def parse_quantity(text: str) -> tuple[float, str]:
    """A number with its unit (``"178cm"``, ``"+5 cm"``, ``"72kg"``, ``"160lb"``) as
    ``(value in metres or kilograms, "m" or "kg")``.

    Raises:
        ValueError: no unit, an unknown unit, or no number before it.

    >>> parse_quantity("178cm")
    (1.78, 'm')
    >>> parse_quantity("+5 cm")
    (0.05, 'm')
    >>> parse_quantity("160lb")[1]
    'kg'
    """
    t = text.strip().lower()
    # Longest suffix first: "mm" before "m".
    for suffix, factor, kind in sorted(
        [(u, f, "m") for u, f in LENGTH_UNITS.items()] + [(u, f, "kg") for u, f in MASS_UNITS.items()],
        key=lambda x: -len(x[0]),
    ):
        if t.endswith(suffix):
            number = t[: -len(suffix)].strip()
            try:
                value = float(number)
            except ValueError:
                break
            if not math.isfinite(value):
                break
            return round(value * factor, 12), kind
    units = ", ".join([*LENGTH_UNITS, *MASS_UNITS])
    raise ValueError(f"needs a number with a unit ({units}; e.g. 178cm, 72kg), got {text!r}")


def unit_hint(value: float, kind: str) -> str:
    """Why ``value`` (said to be in metres, ``kind="m"``, or kilograms, ``"kg"``) is too large
    for a body: a sentence naming the unit it looks like, or ``""``.

    >>> unit_hint(1780.0, "m")
    ' It looks like centimetres or millimetres: springjax takes metres (e.g. 1.78).'
    """
    if value <= PLAUSIBLE[kind][1]:
        return ""
    if kind == "m":
        return " It looks like centimetres or millimetres: springjax takes metres (e.g. 1.78)."
    return " It looks like grams or pounds: springjax takes kilograms."


def body_height_hint(height: float) -> str:
    """The unit a body ``height`` tall (in its own units) looks like, when not metres, or ``""``.

    >>> body_height_hint(1750.0)
    ' (millimetres? springjax works in metres: divide by 1000)'
    """
    if height > 500:
        return " (millimetres? springjax works in metres: divide by 1000)"
    if height > 30:
        return " (centimetres? divide by 100)"
    return ""
