# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The paper's experiments
#
# Table II, the 23 × 23 leakage matrix, Figures 8–12 and the small-vs-large dataset comparison
# of Yang et al. (2014), each computed with `springjax.experiments`. The default model is
# trained on 3,000 bodies; the paper's "small dataset" has 114. Set `SPRINGJAX_NOTEBOOK_BODIES`
# for a quicker (and less accurate) run.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

import springjax as sj
from springjax import experiments

N_LARGE = int(os.environ.get("SPRINGJAX_NOTEBOOK_BODIES", "3000"))
N_SMALL = min(114, N_LARGE // 2)
large = sj.load_default_model(n=N_LARGE)
small = sj.SpringModel.train(sj.sample_population(N_SMALL, seed=0))
print(f"large: {large.info['n_bodies']} bodies, small: {small.info['n_bodies']} bodies")

# %% [markdown]
# ## Table II: +5 cm calf circumference on the mean body
#
# Offsets (cm) of the eight parameters the paper reports. The local mapping should leave all but
# the calf (and, a little, its neighbours) alone.

# %%
rows = [("paper", mp, list(experiments.PAPER_TABLE2[mp])) for mp in ("global", "local")]
for label, model in ((f"springjax {N_LARGE}", large), (f"springjax {N_SMALL}", small)):
    t2 = experiments.table2(model)
    rows += [(label, mp, [100 * t2[mp][n] for n in experiments.TABLE2_COLUMNS]) for mp in ("global", "local")]
print(f"{'':18} {'mapping':7} " + " ".join(f"{s:>6}" for s in experiments.TABLE2_SHORT))
for label, mp, vals in rows:
    print(f"{label:18} {mp:7} " + " ".join(f"{v:+6.2f}" for v in vals))

# %% [markdown]
# ## Leakage: every edit against every parameter
#
# Row *i*: the change of each parameter per unit of intended change when parameter *i* is edited
# by one training standard deviation. The identity matrix means no leakage at all.

# %%
fig, axes = plt.subplots(1, 2, figsize=(15, 7))
for ax, mp in zip(axes, ("global", "local"), strict=True):
    m = experiments.leakage_matrix(large, mp)
    im = ax.imshow(np.abs(m), vmin=0, vmax=1, cmap="magma_r")
    ax.set_title(f"{mp} mapping: |change| per unit of intended change")
    ax.set_xticks(range(23), large.parameter_names, rotation=90, fontsize=7)
    ax.set_yticks(range(23), large.parameter_names, fontsize=7)
    off = np.abs(m - np.diag(np.diag(m))).mean()
    ax.set_xlabel(f"mean |off-diagonal| = {off:.3f}")
fig.colorbar(im, ax=axes, fraction=0.025)
plt.show()

# %% [markdown]
# ## Figures 8–12
#
# Each row: the mean body, then one edit of +2 training standard deviations per body.

# %%
FIGURES = [
    ("Fig. 8: thickness (side view)", large, ["chest_thickness", "waist_thickness", "hip_thickness"], "local",
     ("side",)),
    ("Fig. 9: legs", large, ["thigh_length", "calf_length", "thigh_circumference", "calf_circumference"], "local",
     ("front",)),
    ("Fig. 10: head height, global / small", small, ["head_height"], "global", ("front",)),
    ("Fig. 10: head height, local / large", large, ["head_height"], "local", ("front",)),
    ("Fig. 11: thigh and calf, global / small", small, ["thigh_circumference", "calf_circumference"], "global",
     ("front",)),
    ("Fig. 11: thigh and calf, local / large", large, ["thigh_circumference", "calf_circumference"], "local",
     ("front",)),
]  # fmt: skip
for title, model, edits, mp, views in FIGURES:
    fig, ax = plt.subplots(figsize=(2.6 * (len(edits) + 1), 4.2))
    experiments.render_edits(ax, model, edits, mp, views=views)
    ax.set_title(f"{title} (trained on {model.info['n_bodies']} bodies)", fontsize=9)
    plt.show()

# %% [markdown]
# ## Fig. 12: small vs large training set
#
# The same local-mapping edit (+2 sd chest breadth and thickness) from a model trained on the
# small and on the large population, and how far each model's edits leak.

# %%
fig, axes = plt.subplots(2, 1, figsize=(8, 8.4))
for ax, model in zip(axes, (small, large), strict=True):
    experiments.render_edits(ax, model, ["chest_breadth", "chest_thickness"], "local")
    ax.set_title(f"local mapping, trained on {model.info['n_bodies']} bodies", fontsize=9)
plt.show()
for model in (small, large):
    m = experiments.leakage_matrix(model, "local")
    off, diag = np.abs(m - np.diag(np.diag(m))).mean(), np.diag(m).mean()
    print(f"{model.info['n_bodies']:5d} bodies: mean |off-diagonal| leakage {off:.4f}, mean diagonal {diag:.3f}")
