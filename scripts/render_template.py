"""Render the template coloured by part with its landmarks: docs/images/template_parts.png.

Run: python scripts/render_template.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import springjax as sj
from springjax.render import PART_COLOURS, render_views


def main(out: Path = Path("docs/images/template_parts.png")) -> None:
    t = sj.load_template()
    fig, axes = plt.subplots(1, 2, figsize=(10, 7), dpi=110)
    lm = np.array([t.vertices[i] for i in t.landmarks.values()])
    render_views(axes, t.vertices, t.faces, face_colours=PART_COLOURS[t.face_parts], points=lm)
    axes[0].set_title("front (parts, landmarks)")
    axes[1].set_title("side (from the left)")
    handles = [
        plt.Line2D([], [], marker="s", ls="", color=PART_COLOURS[i], label=n) for i, n in enumerate(t.part_names)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=8, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
