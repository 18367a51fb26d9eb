"""The paper's experiments as functions: Table II, the leakage matrix, Figure 8–12 rows.

Used by ``benchmarks/paper_table2.py``, ``scripts/render_paper_figures.py`` and the
notebooks, so each figure has one definition.

Example::

    model = load_default_model()
    table = table2(model)                  # {mapping: {parameter: offset in metres}}
    round(100 * table["local"]["calf_circumference"], 2)  # 5.02 on the default model
"""

import numpy as np

from .measure_table import PARAMETER_PARTS
from .model import SpringModel
from .render import render_views

__all__ = [
    "PAPER_TABLE2",
    "TABLE2_COLUMNS",
    "TABLE2_SHORT",
    "adjacent_parameters",
    "edit_offsets",
    "leakage_matrix",
    "render_edits",
    "table2",
]

# Table II of the paper: +5 cm calf circumference on the mean body, offsets (cm) of
# TC CC FL UAL CC1 CC2 WC1 WC2.
TABLE2_COLUMNS = (
    "thigh_circumference",
    "calf_circumference",
    "forearm_length",
    "upper_arm_length",
    "chest_breadth",
    "chest_thickness",
    "waist_breadth",
    "waist_thickness",
)
TABLE2_SHORT = ("TC", "CC", "FL", "UAL", "CC1", "CC2", "WC1", "WC2")
PAPER_TABLE2 = {
    "global": (0.70, 5.04, -0.39, -0.10, 0.65, 0.46, -0.12, -0.10),
    "local": (0.04, 5.02, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01),
}


def edit_offsets(model: SpringModel, name: str, delta: float, mapping: str = "local", base=None) -> np.ndarray:
    """Change of all L semantic parameters (metres) when ``name`` is edited by ``delta``.

    The body ``base`` (the mean parameters by default) is generated, reshaped by
    f → f + Δ·e_name, regenerated, and both bodies are re-measured: the result is
    measure(generate(f + Δ e)) − measure(generate(f)), the quantity of the paper's Table II.
    """
    f = model.mean_parameters if base is None else base
    v0 = model.generate(f, mapping=mapping)
    v1 = model.reshape(f, {name: delta}, mapping=mapping)
    return np.asarray(model.measure(v1) - model.measure(v0))


def table2(model: SpringModel, *, delta: float = 0.05) -> dict[str, dict[str, float]]:
    """Table II: offsets (metres) of every parameter after +``delta`` calf circumference."""
    return {
        mp: dict(
            zip(model.parameter_names, map(float, edit_offsets(model, "calf_circumference", delta, mp)), strict=True)
        )
        for mp in ("global", "local")
    }


def leakage_matrix(model: SpringModel, mapping: str = "local") -> np.ndarray:
    """(L, L): row i is the change of every parameter per unit of intended change when
    parameter i is edited by one training standard deviation (the identity is no leakage)."""
    rows = []
    for i, name in enumerate(model.parameter_names):
        delta = float(model.std_parameters[i])
        rows.append(edit_offsets(model, name, delta, mapping) / delta)
    return np.stack(rows)


def adjacent_parameters(model: SpringModel, a: str, b: str) -> bool:
    """Parameters ``a`` and ``b`` share a rigid part, or their parts touch (the paper's
    "adjacent parts", where a local edit may legitimately move a measurement)."""
    t = model.template
    pa = {t.part_index(p) for p in PARAMETER_PARTS[a]}
    pb = {t.part_index(p) for p in PARAMETER_PARTS[b]}
    if pa & pb:
        return True
    e, lab = t.edges, t.vertex_parts
    touching = {(int(x), int(y)) for x, y in zip(lab[e[:, 0]], lab[e[:, 1]], strict=True) if x != y}
    return any((x, y) in touching or (y, x) in touching for x in pa for y in pb)


def render_edits(
    ax,
    model: SpringModel,
    edits: list[str],
    mapping: str = "local",
    *,
    views: tuple[str, ...] = ("front",),
    sds: float = 2.0,
    gap: float = 0.75,
) -> None:
    """One row of Figures 8–12 on a matplotlib axis: the mean body, then each edit of
    ``sds`` training standard deviations, side by side."""
    t = model.template
    f = model.mean_parameters
    bodies = [("mean body", model.generate(f, mapping=mapping))]
    for name in edits:
        i = model.parameter_names.index(name)
        v = model.reshape(f, {name: sds * float(model.std_parameters[i])}, mapping=mapping)
        bodies.append((f"+{name.replace('_', ' ')}", v))
    for k, (label, v) in enumerate(bodies):
        render_views([ax], np.asarray(v), t.faces, views=views, offset_x=gap * k)
        ax.text(gap * k, -0.1, label, ha="center", fontsize=7)
    ax.set_ylim(-0.2, 2.0)
