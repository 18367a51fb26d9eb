"""``springjax app``: a local web page to make, measure and reshape a body (viser).

The page is served by `viser <https://viser.studio>`_, the body-model community's library for
interactive 3D in the browser: its client (three.js and a React panel of inputs, sliders and
buttons) ships inside the Python wheel, so the page works offline with no CDN, and the page's
logic stays in Python, on the server, beside the model. Each visitor (browser tab) gets a
:class:`~springjax.app_session.Session`, which does the work; this module only lays out the
panels and shows what the session returns:

* **Measurements**: any subset of tape measures in cm or inches (kg or lb), how far off they may
  be (exact, or taken by hand: 5 or 10 mm), *Fit*, then a table
  of target, achieved and error (missed targets marked) and the predicted unstated measures
  with ± one sd; warnings for a fit that did not converge or lies beyond the population;
* **Reshape**: a slider for each of the 23 semantic parameters (cm), the local / global
  mapping, a reset;
* **View**: pose presets, a colour map of each vertex's displacement from the mean body or from
  the body before the last edit, and downloads (OBJ, PLY, rigged GLB, measurements JSON).

A value that cannot be used gets a message under its field; any other error a message in the
panel. A callback never raises into the server, which keeps serving.
"""

import functools
import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
import trimesh
import viser

from .app_session import FIT_FIELDS, LENGTH_UNITS, MASS_UNITS, POSES, TAPE_ERRORS, FieldError, FitView, Session
from .errors import InputError
from .measurements import MEASUREMENTS
from .model import SpringModel, load_default_model

__all__ = ["App", "serve"]

log = logging.getLogger(__name__)

_OTHER = "other"  # the free field of "name = value" pairs


class App:
    """A running page: ``url`` to open, ``stop()`` to end it (see :func:`serve`)."""

    def __init__(self, model: SpringModel, host: str, port: int):
        self.model = model
        self.server = viser.ViserServer(host=host, port=port, label="springjax", verbose=False)
        self.pages: list[_Page] = []
        self._lock = threading.Lock()
        camera = self.server.initial_camera  # in front of the body (+Z), a little above its middle
        camera.up, camera.look_at, camera.position = (0.0, 1.0, 0.0), (0.0, 0.9, 0.0), (0.0, 1.2, 3.4)
        self.server.on_client_connect(self._connect)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def _connect(self, client: viser.ClientHandle) -> None:
        page = _Page(client, self.model)
        with self._lock:
            self.pages.append(page)

    def stop(self) -> None:
        """Stop serving (the port is freed)."""
        self.server.stop()


def serve(model: SpringModel | None = None, *, host: str = "127.0.0.1", port: int = 8080) -> App:
    """Start the page for ``model`` (the default model if ``None``) and return at once.

    Args:
        host: the address to listen on; ``127.0.0.1`` keeps the page on this machine,
            ``0.0.0.0`` serves the network.
        port: the port; the next free one if it is taken (``App.url`` says which).

    Example::

        app = sj.app.serve()
        print(app.url)  # open it in a browser
        app.stop()
    """
    return App(load_default_model() if model is None else model, host, port)


def _md_table(header: tuple[str, ...], rows: Sequence[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


class _Page:
    """One visitor's panels and 3D view, bound to one :class:`Session`."""

    def __init__(self, client: viser.ClientHandle, model: SpringModel):
        self.client = client
        self.session = Session(model)
        self.faces = np.asarray(model.template.faces)
        self.colour_by = "none"
        self._syncing = False
        gui = client.gui
        client.scene.set_up_direction("+y")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Measurements"):
            self.length_unit = gui.add_dropdown("Length unit", tuple(LENGTH_UNITS), initial_value="cm")
            self.mass_unit = gui.add_dropdown("Mass unit", tuple(MASS_UNITS), initial_value="kg")
            self.fields = {}
            self.field_errors = {}
            for name, label in FIT_FIELDS:
                self.fields[name] = gui.add_text(label, "")
                self.field_errors[name] = gui.add_markdown("", visible=False)
            self.fields[_OTHER] = gui.add_text("Other", "", hint="name = value, …  e.g. knee = 38, neck_base = 42")
            self.field_errors[_OTHER] = gui.add_markdown("", visible=False)
            self.tape_error = gui.add_dropdown(
                "Tape error",
                tuple(TAPE_ERRORS),
                initial_value="exact (1 mm)",
                hint="how far the tapes may be off; taken by hand, a few mm (taken as exact, they bend the body)",
            )
            fit = gui.add_button("Fit")
            self.fit_status = gui.add_markdown("Enter any of the measurements, then press *Fit*.")
            self.fit_table = gui.add_markdown("")
        with tabs.add_tab("Reshape"):
            self.mapping = gui.add_dropdown("Mapping", ("local", "global"), initial_value="local")
            reset = gui.add_button("Reset")
            self.sliders = {}
            f = self.session.parameters
            for i, name in enumerate(self.session.names):
                lo, hi = self.session.ranges[name]
                label = name.replace("_", " ").capitalize() + " (cm)"
                self.sliders[name] = gui.add_slider(
                    label, min=round(100 * lo, 1), max=round(100 * hi, 1), step=0.1, initial_value=round(100 * f[i], 1)
                )
            self.reshape_status = gui.add_markdown("")
        with tabs.add_tab("View"):
            self.pose = gui.add_dropdown("Pose", tuple(POSES), initial_value="A-pose")
            self.colour = gui.add_dropdown(
                "Colour", ("none", "mean", "last edit"), initial_value="none", hint="displacement from…"
            )
            gui.add_markdown("Colour: blue = unmoved, white = 1 cm, red = 2 cm or more.")
            downloads = {kind: gui.add_button(f"Download {kind.upper()}") for kind in ("obj", "ply", "glb", "json")}
            self.view_status = gui.add_markdown("")

        fit.on_click(self._guard(self.fit_status, self._fit))
        reset.on_click(self._guard(self.reshape_status, self._reset))
        self.mapping.on_update(
            self._guard(self.reshape_status, lambda: self._show(self.session.set_mapping(self.mapping.value)))
        )
        for name, slider in self.sliders.items():
            slider.on_update(self._guard(self.reshape_status, functools.partial(self._slide, name, slider)))
        self.pose.on_update(self._guard(self.view_status, lambda: self._show(self.session.set_pose(self.pose.value))))
        self.colour.on_update(self._guard(self.view_status, self._recolour))
        for kind, button in downloads.items():
            button.on_click(self._guard(self.view_status, functools.partial(self._download, kind)))
        self._show(self.session.vertices)

    # -- plumbing ------------------------------------------------------------------------------

    def _guard(self, status, action: Callable[[], object]) -> Callable:
        """A callback that runs ``action`` and writes any error into ``status`` instead of raising."""

        def callback(_event=None) -> None:
            if self._syncing:
                return
            try:
                action()
            except FieldError as err:
                self._field_error(err.field, str(err))
            except InputError as err:
                status.content = f"**Error:** {err}"
            except Exception as err:  # the page stays up; the server log has the traceback
                log.exception("springjax app: a callback failed")
                status.content = f"**Error:** springjax could not do this: {type(err).__name__}: {err}"

        return callback

    def _field_error(self, field: str, message: str) -> None:
        handle = self.field_errors.get(field, self.field_errors[_OTHER])
        handle.content = f"⚠ {message}"
        handle.visible = True
        self.fit_status.content = "**Not fitted:** correct the marked field."

    def _show(self, vertices: np.ndarray) -> None:
        colours = self.session.colours(self.colour_by)
        mesh = trimesh.Trimesh(np.asarray(vertices, np.float32), self.faces, vertex_colors=colours, process=False)
        self.client.scene.add_mesh_trimesh("/body", mesh)

    def _sync_sliders(self) -> None:
        self._syncing = True
        try:
            for i, name in enumerate(self.session.names):
                s = self.sliders[name]
                s.value = float(np.clip(round(100 * self.session.parameters[i], 1), s.min, s.max))  # type: ignore[misc]
        finally:
            self._syncing = False

    # -- actions -------------------------------------------------------------------------------

    def _texts(self) -> dict[str, str]:
        texts = {name: self.fields[name].value for name, _ in FIT_FIELDS}
        other = self.fields[_OTHER].value.strip()
        if other:
            for item in other.replace(";", ",").split(","):
                if not item.strip():
                    continue
                if "=" not in item:
                    raise FieldError(_OTHER, f"{item.strip()!r} is not 'name = value' (e.g. knee = 38)")
                name, value = (x.strip() for x in item.split("=", 1))
                key = name.lower().replace(" ", "_")
                if key in texts:
                    raise FieldError(_OTHER, f"{name} has its own field above: enter it there")
                try:
                    MEASUREMENTS[key]
                except KeyError as err:
                    raise FieldError(_OTHER, str(err).strip("'\"")) from None
                texts[key] = value
        return texts

    def _fit(self) -> None:
        for handle in self.field_errors.values():
            handle.visible = False
        texts = self._texts()
        try:
            targets = self.session.read_fields(texts, self.length_unit.value, self.mass_unit.value)
        except FieldError as err:  # a name typed into the free field is shown under it
            if err.field not in self.field_errors:
                raise FieldError(_OTHER, f"{err.field}: {err}") from None
            raise
        self.fit_status.content = (
            f"Fitting to {len(targets)} measurements… (a process's first fit loads its programs, or compiles "
            "them after an upgrade: seconds to a couple of minutes)"
        )
        t0 = time.perf_counter()
        view = self.session.fit(targets, TAPE_ERRORS[self.tape_error.value])
        self._sync_sliders()
        self._show(self.session.vertices)
        self.fit_table.content = self._render_fit(view)
        took = time.perf_counter() - t0
        if view.ok:
            self.fit_status.content = f"**Fitted** every target ({took:.1f} s)."
        else:
            self.fit_status.content = "**Fitted, with warnings:** " + "; ".join(view.warnings) + "."

    def _fmt(self, name: str, value: float, signed: bool = False) -> str:
        if MEASUREMENTS[name].unit == "kg":
            unit = self.mass_unit.value
            x = value / MASS_UNITS[unit]
            return f"{x:+.2f} {unit}" if signed else f"{x:.2f} {unit}"
        unit = self.length_unit.value
        x = value / LENGTH_UNITS[unit]
        return f"{x:+.2f} {unit}" if signed else f"{x:.1f} {unit}"

    def _render_fit(self, view: FitView) -> str:
        rows = [
            (name, self._fmt(name, t), self._fmt(name, a), self._fmt(name, e, signed=True), "missed" if m else "ok")
            for name, t, a, e, m in view.rows
        ]
        out = _md_table(("measurement", "target", "achieved", "error", ""), rows)
        if view.predicted:
            pred = [(n, f"{self._fmt(n, v)} ± {self._fmt(n, s).split()[0]}") for n, v, s in view.predicted]
            out += "\n\n**Predicted, not given** (± one sd):\n\n" + _md_table(("measurement", "value"), pred)
        return out

    def _slide(self, name: str, slider) -> None:
        self._show(self.session.set_parameter(name, float(slider.value) / 100.0))
        self.reshape_status.content = ""

    def _reset(self) -> None:
        self._show(self.session.reset())
        self._sync_sliders()
        self.fit_table.content = ""
        self.fit_status.content = "Reset to the mean body."
        self.reshape_status.content = ""

    def _recolour(self) -> None:
        self.colour_by = self.colour.value
        self._show(self.session.vertices)

    def _download(self, kind: str) -> None:
        self.view_status.content = f"Preparing {kind.upper()}…"
        name, data = self.session.download(kind)
        self.client.send_file_download(name, data, save_immediately=True)
        self.view_status.content = f"Sent {name} ({len(data) / 1e6:.1f} MB)."
