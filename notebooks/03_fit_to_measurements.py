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
# # Fit a body to tape measurements
#
# Enter what you measured (any subset of the tape set and the 23 semantic parameters, in metres
# and kilograms), fit, and compare the fitted body with the mean body. `fit_measurements` solves
# a Levenberg–Marquardt problem with a population prior, so the measurements you did *not* give
# come out plausible, each with an uncertainty. Set `SPRINGJAX_NOTEBOOK_BODIES` for a smaller
# (quicker to train, less accurate) model.

# %%
import os

import numpy as np
import plotly.io as pio
from IPython.display import HTML, display

import springjax as sj
from springjax.viewer import body_figure

pio.renderers.default = "notebook"
model = sj.load_default_model(n=int(os.environ.get("SPRINGJAX_NOTEBOOK_BODIES", "3000")))

# %% [markdown]
# ## Your measurements
#
# Names accept the usual aliases (`chest`, `waist`, `hips`, …); see `sj.MEASUREMENTS`.

# %%
targets = {
    "stature": 1.78,
    "chest": 1.00,
    "waist": 0.86,
    "hips": 1.02,
    "inseam": 0.82,
}
fit = sj.fit_measurements(model, targets)
print(fit.table(targets))
print(f"converged: {bool(fit.success)}; distance from the population mean: {float(fit.prior_distance):.2f} sd"
      + ("  (implausible: far outside the training bodies)" if bool(fit.implausible) else ""))  # fmt: skip

# %% [markdown]
# ## The fitted body next to the mean body

# %%
mean_body = np.asarray(model.generate(model.mean_parameters))
body_figure({"mean body": mean_body, "fitted": np.asarray(fit.vertices)}, model.template.faces,
            title="mean body vs your fit").show()  # fmt: skip

# %% [markdown]
# ## Residuals of what you gave, predictions of what you did not
#
# Residual = achieved − target. The uncertainty (±1 sd) of an unstated measurement is the
# Gauss–Newton estimate: how much it may vary among bodies that meet your targets about as well.

# %%
rows = [f"<tr><td>{n}</td><td>{1000 * float(fit.residuals[n]):+.2f} mm</td></tr>" for n in fit.residuals]
display(HTML("<b>given</b><table><tr><th>measurement</th><th>residual</th></tr>" + "".join(rows) + "</table>"))
rows = []
for name in sorted(fit.predicted):
    unit, k = ("kg", 1.0) if name == "weight" else ("cm", 100.0)
    rows.append(f"<tr><td>{name}</td><td>{k * float(fit.predicted[name]):.1f} {unit}</td>"
                f"<td>± {k * float(fit.uncertainty[name]):.1f}</td></tr>")  # fmt: skip
display(HTML("<b>predicted</b><table><tr><th>measurement</th><th>value</th><th>uncertainty</th></tr>"
             + "".join(rows) + "</table>"))  # fmt: skip

# %% [markdown]
# ## Tapes taken by hand
#
# Each target counts by its tolerance, 1 mm by default: taken as exact. Tapes taken by hand are
# off by several millimetres, and a fit that takes them as exact bends the body to meet those
# errors. Give them a tolerance of their error: the body stays nearer the population, and the
# fit of tapes 5 mm off lands nearer the person (the README's "Tapes taken by hand" measures it).

# %%
by_hand = sj.fit_measurements(model, targets, tolerances=0.005)  # metres, every length target
print(by_hand.table(targets))
print(f"distance from the population mean: {float(by_hand.prior_distance):.2f} sd "
      f"(exact targets: {float(fit.prior_distance):.2f} sd)")  # fmt: skip

# %% [markdown]
# ## Contradictory targets do not crash
#
# A very short person with a very long inseam cannot exist; the fit says which targets it missed.

# %%
odd = sj.fit_measurements(model, {"stature": 1.50, "inseam": 0.95})
print(odd.table({"stature": 1.50, "inseam": 0.95}))
print("missed:", [n for n, m in odd.missed.items() if bool(m)])
