"""springjax.units: the one place that converts what people write into metres and kilograms."""

import pytest

from springjax import units


@pytest.mark.parametrize(
    ("text", "expected"),
    [("178cm", (1.78, "m")), ("1780 mm", (1.78, "m")), ("1.78m", (1.78, "m")), ("+5cm", (0.05, "m")),
     ("-2.5 cm", (-0.025, "m")), ("70in", (1.778, "m")), ("72kg", (72.0, "kg")), ("160lb", (72.5747792, "kg"))],
)  # fmt: skip
def test_quantities_are_parsed_into_metres_and_kilograms(text, expected):
    value, kind = units.parse_quantity(text)
    assert kind == expected[1] and value == pytest.approx(expected[0], rel=1e-9)


@pytest.mark.parametrize("text", ["178", "cm", "1.7 feet", "nan cm", "inf kg", "1,78m", ""])
def test_a_quantity_without_a_number_and_a_known_unit_is_refused(text):
    with pytest.raises(ValueError, match="needs a number with a unit"):
        units.parse_quantity(text)


def test_factors_and_hints():
    assert units.length_factor("mm") == 0.001 and units.from_si(72.0, "kg") == 72.0
    with pytest.raises(ValueError, match=r"units must be one of \['cm', 'in', 'm', 'mm'\]"):
        units.length_factor("ft")
    assert units.unit_hint(2.0, "m") == "" and "grams or pounds" in units.unit_hint(70_000.0, "kg")
    assert "centimetres" in units.body_height_hint(175.0) and units.body_height_hint(1.75) == ""
