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
# # Explore body shape with SPRING
#
# Move the sliders to change any of the paper's 23 semantic parameters (in training standard
# deviations from the mean body), switch between the **local** mapping (each edit stays on its
# own body part) and the **global** one, and watch the body and its tape measurements follow.
# The 3D view is a plotly figure: drag to rotate, scroll to zoom. It works offline, and in the
# notebook's static HTML export.
#
# The first run trains the default model on 3,000 bodies (about two minutes on two cores,
# then cached). Set `SPRINGJAX_NOTEBOOK_BODIES` to train a smaller one.

# %%
import os

import ipywidgets as widgets
import numpy as np
import plotly.graph_objects as go
import plotly.io as pio
from IPython.display import HTML, display

import springjax as sj
from springjax.meshfiles import write_mesh
from springjax.viewer import body_figure

pio.renderers.default = "notebook"  # embed plotly.js: no internet needed, survives HTML export
N_BODIES = int(os.environ.get("SPRINGJAX_NOTEBOOK_BODIES", "3000"))
model = sj.load_default_model(n=N_BODIES)
faces, names = model.template.faces, model.parameter_names
TAPE = ["stature", "chest_circumference", "natural_waist_circumference", "max_hip_circumference",
        "inseam", "arm_length", "neck_circumference", "weight"]  # fmt: skip
print(f"model trained on {model.info['n_bodies']} bodies; {len(names)} semantic parameters")


# %% [markdown]
# ## The controls
#
# `body(z, mapping)` is all the sliders do: parameters f = mean + z · sd, then one call to
# `SpringModel.generate`, a single matrix product.


# %%
def body(z: np.ndarray, mapping: str) -> np.ndarray:
    return np.asarray(model.generate(model.mean_parameters + z * model.std_parameters, mapping=mapping))


def measurement_table(vertices: np.ndarray, reference: np.ndarray) -> str:
    now, ref = sj.measure(vertices, TAPE), sj.measure(reference, TAPE)
    rows = []
    for name in TAPE:
        unit, k = ("kg", 1.0) if name == "weight" else ("cm", 100.0)
        a, b = k * float(now[name]), k * float(ref[name])
        rows.append(f"<tr><td>{name}</td><td>{a:.1f} {unit}</td><td>{a - b:+.1f}</td></tr>")
    return "<table><tr><th>measurement</th><th>value</th><th>vs mean</th></tr>" + "".join(rows) + "</table>"


sliders = {
    n: widgets.FloatSlider(value=0.0, min=-3.0, max=3.0, step=0.25, description=n, continuous_update=False,
                           style={"description_width": "170px"}, layout={"width": "420px"})
    for n in names
}  # fmt: skip
mapping = widgets.ToggleButtons(options=["local", "global"], description="mapping")
mean_body = body(np.zeros(len(names)), "local")
# A FigureWidget updates its mesh in place when a slider moves (no re-render of the page).
view = go.FigureWidget(body_figure({"edited": mean_body}, faces, height=520))
table = widgets.HTML(measurement_table(mean_body, mean_body))
out_path = widgets.Text(value="my_body.obj", description="file")
save, status = widgets.Button(description="Save mesh", icon="save"), widgets.Label()


def current() -> np.ndarray:
    return body(np.array([sliders[n].value for n in names]), mapping.value)


def update(_=None) -> None:
    v = current()
    with view.batch_update():
        view.data[0].x, view.data[0].y, view.data[0].z = v[:, 0] - v[:, 0].mean(), v[:, 1], v[:, 2]
    table.value = measurement_table(v, mean_body)


def on_save(_) -> None:
    path = write_mesh(out_path.value, current(), faces)
    status.value = f"wrote {path}"


for w in (*sliders.values(), mapping):
    w.observe(update, names="value")
save.on_click(on_save)
display(widgets.HBox([widgets.VBox([mapping, *sliders.values()]), widgets.VBox([view, table, out_path, save, status])]))

# %% [markdown]
# ## The same thing without widgets
#
# In a static copy of this notebook (or to script it), set the sliders in code. Here: a taller,
# broader-chested body next to the mean body, and its measurements.

# %%
sliders["chest_breadth"].value = 2.0
sliders["thigh_length"].value = 1.5
edited = current()
body_figure({"mean body": mean_body, "edited (local)": edited}, faces, title="mean body vs edited").show()
display(HTML(measurement_table(edited, mean_body)))

# %% [markdown]
# Saving writes an OBJ or PLY (the button above does the same):

# %%
on_save(None)
print(status.value)
assert os.path.isfile(out_path.value)
