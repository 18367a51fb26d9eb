"""Renders of the paper's Figures 8-12 with springjax models (docs/images/fig*.png).

Fig. 8: the mean body, then + chest / waist / hip thickness. Fig. 9: + thigh length, calf
length, thigh and calf circumference. Fig. 10: + head height, global (114 bodies) vs local
(3,000). Fig. 11: + thigh / calf circumference, global (114) vs local (3,000). Fig. 12: +
chest breadth / thickness, local mapping trained on 114 vs 3,000 bodies. Edits are +2 training
standard deviations of the parameter. Run: python scripts/render_paper_figures.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from springjax.experiments import render_edits
from springjax.model import SpringModel, load_default_model
from springjax.population import sample_population


def main(folder: Path = Path("docs/images")) -> None:
    large = load_default_model()
    small = SpringModel.train(sample_population(114, seed=0))
    folder.mkdir(parents=True, exist_ok=True)
    figs = {
        "fig08_thickness.png": [(large, ["chest_thickness", "waist_thickness", "hip_thickness"], "local", ("side",))],
        "fig09_legs.png": [
            (large, ["thigh_length", "calf_length", "thigh_circumference", "calf_circumference"], "local", ("front",))
        ],
        "fig10_head_height.png": [
            (small, ["head_height"], "global", ("front",)),
            (large, ["head_height"], "local", ("front",)),
        ],
        "fig11_thigh_calf.png": [
            (small, ["thigh_circumference", "calf_circumference"], "global", ("front",)),
            (large, ["thigh_circumference", "calf_circumference"], "local", ("front",)),
        ],
        "fig12_chest_small_large.png": [
            (small, ["chest_breadth", "chest_thickness"], "local", ("front",)),
            (large, ["chest_breadth", "chest_thickness"], "local", ("front",)),
        ],
    }
    for name, rows in figs.items():
        fig, axes = plt.subplots(len(rows), 1, figsize=(3.2 * (len(rows[0][1]) + 1), 4.6 * len(rows)), squeeze=False)
        for ax, (model, edits, mapping, views) in zip(axes[:, 0], rows, strict=True):
            render_edits(ax, model, edits, mapping, views=views)
            ax.set_title(f"{mapping} mapping, trained on {model.info['n_bodies']} bodies", fontsize=9)
        fig.tight_layout()
        fig.savefig(folder / name, dpi=80)
        plt.close(fig)
        print(f"wrote {folder / name}")


if __name__ == "__main__":
    main()
