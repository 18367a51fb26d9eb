"""Interactive 3D views of bodies for notebooks (plotly ``Mesh3d``).

Plotly was chosen because its figures work offline twice over: in Jupyter (plotly.js ships
inside the Python package, no CDN) and in a static HTML export of the notebook (the figure's
data and plotly.js are embedded in the cell output), with rotate/zoom in both. pythreejs and
k3d need a live kernel or a widget-state export to show anything. Install with
``pip install springjax[notebooks]``.

Example::

    fig = body_figure({"mean": model.generate(model.mean_parameters)}, model.template.faces)
    fig.show()
"""

from collections.abc import Mapping

import numpy as np

__all__ = ["body_figure"]

_SKIN = ("#e8c4aa", "#9fc5e8", "#b6d7a8", "#f9cb9c", "#d5a6bd")


def body_figure(
    bodies: Mapping[str, np.ndarray] | np.ndarray,
    faces: np.ndarray,
    *,
    gap: float = 0.1,
    colours: tuple[str, ...] = _SKIN,
    height: int = 560,
    title: str | None = None,
):
    """A plotly figure of one body or several side by side (Y up, looking at the front).

    Args:
        bodies: (V, 3) vertices, or ``{label: (V, 3) vertices}`` drawn left to right; the
            first is centred on x = 0.
        faces: (F, 3) triangles.
        gap: space between one body's widest point and the next one's, metres.
        colours: one colour per body, cycled.
        height: figure height in pixels.
        title: figure title.

    Returns:
        a ``plotly.graph_objects.Figure``.
    """
    try:
        import plotly.graph_objects as go  # noqa: PLC0415 (optional: the [notebooks] extra)
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("the 3D viewer needs plotly: pip install 'springjax[notebooks]'") from err
    if not isinstance(bodies, Mapping):
        bodies = {"body": bodies}
    if not bodies:
        raise ValueError("no bodies to show")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    traces = []
    right_edge = None
    for k, (label, vertices) in enumerate(bodies.items()):
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or f.max() >= len(v):
            raise ValueError(f"body {label!r}: vertices must have shape (V, 3) matching the faces, got {v.shape}")
        x = v[:, 0] - v[:, 0].mean()
        if right_edge is not None:
            x += right_edge + gap - x.min()
        right_edge = x.max()
        traces.append(
            go.Mesh3d(
                x=x, y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2], name=str(label),
                color=colours[k % len(colours)], flatshading=False, showlegend=len(bodies) > 1,
                lighting={"ambient": 0.45, "diffuse": 0.8, "specular": 0.15, "roughness": 0.6},
                lightposition={"x": 0, "y": 2e3, "z": 5e3}, hovertemplate=f"{label}<extra></extra>",
            )
        )  # fmt: skip
    fig = go.Figure(traces)
    fig.update_layout(
        height=height,
        title=title,
        margin={"l": 0, "r": 0, "t": 40 if title else 10, "b": 0},
        scene={
            "aspectmode": "data",
            "camera": {"up": {"x": 0, "y": 1, "z": 0}, "eye": {"x": 0.0, "y": 0.1, "z": 1.6}},
            "xaxis": {"visible": False},
            "yaxis": {"visible": False},
            "zaxis": {"visible": False},
        },
    )
    return fig
