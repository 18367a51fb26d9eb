"""The ``springjax`` command line: ``springjax --help`` lists the commands."""

import atexit
import os
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Annotated, NoReturn

import typer
from typer.core import TyperGroup

from springjax.errors import SpringjaxError

# What a user's mistake or bad file raises; anything else is a bug and keeps its traceback.
_USER_ERRORS = (SpringjaxError, ValueError, OSError)


class _Commands(TyperGroup):
    """The commands, with user errors shown as one line (exit code 1) instead of a traceback;
    ``--debug`` (or ``SPRINGJAX_DEBUG=1``) shows the traceback."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except _USER_ERRORS as err:
            if ctx.params.get("debug") or os.environ.get("SPRINGJAX_DEBUG"):
                raise
            typer.secho(f"error: {err} (--debug shows where)", fg=typer.colors.RED, err=True)
            raise typer.Exit(code=1) from None


app = typer.Typer(
    name="springjax",
    help="Differentiable SPRING human body shape model on free CC0 MakeHuman data.",
    no_args_is_help=True,
    add_completion=False,
    cls=_Commands,
)


def main() -> NoReturn:
    """The ``springjax`` command (the console script and ``python -m springjax``): :data:`app`,
    then an exit that skips the interpreter's teardown.

    Once a command has returned, its files are written and closed; what the interpreter would
    still do is collect every module and free what XLA loaded (each compiled program's kernels),
    which the operating system reclaims at once when the process ends, for a noticeable share of
    a short command's wall time. So the process waits for its own non-daemon threads, runs the
    ``atexit`` handlers (the same as a normal exit, in the same order), flushes its output and
    leaves with :func:`os._exit`. An exception that is not an exit is left to propagate, so it
    prints its traceback as usual. Tests call :data:`app` itself, not this.
    """
    code: object = 0
    try:
        app(prog_name="springjax")
    except SystemExit as done:
        code = done.code
    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message"): printed, and a failure
        typer.echo(str(code), err=True)
        code = 1
    main_thread = threading.current_thread()
    for thread in threading.enumerate():
        if thread is not main_thread and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()  # what a normal exit runs after joining the threads
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`springjax … | head`) or stream
            pass
    os._exit(code)


@app.callback()
def _setup(
    debug: Annotated[bool, typer.Option("--debug", help="Show the traceback of an error.")] = False,
) -> None:
    """Keep XLA's compiled programs between runs, in the springjax cache (``jax/``).

    A fit compiles its solve on first use; every later ``springjax fit`` or ``demo`` in a new
    process then loads it from disk instead (:mod:`springjax.compile_cache`).
    """
    from springjax.compile_cache import use_compile_cache

    use_compile_cache()


def _fail(message: str) -> NoReturn:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=1)


def _option(value, flag: str, **limits):
    """``value`` checked by :func:`springjax.validate.number` under its option's name (``--seed``)."""
    from springjax import validate

    return validate.number(value, flag, **limits)


def _writable(path: Path, flag: str, suffixes: tuple[str, ...] = (".obj", ".ply")) -> Path:
    """Check an output file's option before any work: a known suffix, not a folder, and a
    folder to put it in that exists or can be made and is writable."""
    if suffixes and path.suffix.lower() not in suffixes:
        _fail(f"{flag} {path}: give a file ending in {' or '.join(suffixes)}")
    if path.is_dir():
        _fail(f"{flag} {path} is a folder; give a file name")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        _fail(f"{flag} {path}: cannot write in {folder}")
    return path


@app.command()
def info() -> None:
    """Versions, where the data lives, and template statistics."""
    import importlib.metadata as md

    import springjax
    from springjax import assets

    typer.echo(f"springjax {springjax.__version__}  (Python {sys.version.split()[0]})")
    for pkg in ("jax", "equinox", "optimistix", "lineax", "numpy", "scipy", "trimesh"):
        try:
            typer.echo(f"  {pkg:<11} {md.version(pkg)}")
        except md.PackageNotFoundError:
            typer.echo(f"  {pkg:<11} not installed")
    typer.echo(f"cache folder: {assets.cache_dir()}")
    t0 = time.perf_counter()
    folder = assets.data_dir()
    t = springjax.load_template()
    dt = time.perf_counter() - t0
    typer.echo(f"data folder:  {folder}  ({assets.WHEEL_FILENAME}, sha256 {assets.WHEEL_SHA256[:12]}…)")
    typer.echo(
        f"template:     {t.n_vertices} vertices, {t.n_faces} triangles, {len(t.quads)} quads, "
        f"stature {t.stature:.3f} m, {len(t.part_names)} parts, {len(t.landmarks)} landmarks "
        f"(loaded in {dt:.2f} s)"
    )
    for i, name in enumerate(t.part_names):
        typer.echo(f"  part {i:2d} {name:<12} {int((t.vertex_parts == i).sum()):5d} vertices")


@app.command()
def template(
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Output mesh: .obj or .ply (PLY has per-part colours)."),
    ],
) -> None:
    """Export the template mesh (metres)."""
    import springjax
    from springjax import meshfiles
    from springjax.render import PART_COLOURS

    _writable(out, "--out")
    t = springjax.load_template()
    colours = PART_COLOURS[t.face_parts] if out.suffix.lower() == ".ply" else None  # one colour per part
    meshfiles.write_mesh(out, t.vertices, t.faces, face_colours=colours)
    typer.echo(f"wrote {out}")


dataset_app = typer.Typer(help="Build and inspect population datasets.", no_args_is_help=True)
scan_app = typer.Typer(help="Simulate and inspect raw scans.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
app.add_typer(scan_app, name="scan")


@dataset_app.command("build")
def dataset_build(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output dataset file (.npz), or a folder for a chunked dataset.")
    ],
    n: Annotated[int, typer.Option("--n", help="Number of bodies.")] = 3000,
    seed: Annotated[int, typer.Option(help="Population seed.")] = 0,
    sex: Annotated[str, typer.Option(help="both, female or male.")] = "both",
    chunk: Annotated[int, typer.Option(help="Bodies per resumable chunk.")] = 250,
    asymmetry: Annotated[float, typer.Option(help="Left/right asymmetry of local edits (sd).")] = 0.0,
) -> None:
    """Sample a population and write it; an interrupted build resumes where it stopped."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from springjax.dataset import build_dataset
    from springjax.population import SamplerSettings

    if out.suffix.lower() == ".npz":
        _writable(out, "--out", (".npz",))
    elif out.exists() and not out.is_dir():
        _fail(f"--out {out} is a file: give a .npz file, or a folder for a chunked dataset")
    _option(n, "--n", low=1, integer=True)
    _option(seed, "--seed", low=0, integer=True)
    _option(chunk, "--chunk", low=1, integer=True)
    _option(asymmetry, "--asymmetry", low=0)
    settings = SamplerSettings(sex=sex, asymmetry_sd=asymmetry)
    t0 = time.perf_counter()
    columns = (TextColumn("bodies"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, transient=False) as bar:
        task = bar.add_task("build", total=n)
        build_dataset(
            out,
            n,
            seed=seed,
            settings=settings,
            chunk=chunk,
            on_progress=lambda d, _: bar.update(task, completed=d),
        )
    dt = time.perf_counter() - t0
    typer.echo(f"wrote {out}: {n} bodies in {dt:.1f} s ({n / dt:.0f} bodies/s)")


@dataset_app.command("info")
def dataset_info(path: Annotated[Path, typer.Argument(help="A dataset file or chunked dataset folder.")]) -> None:
    """Print a dataset's provenance and a short summary."""
    import json

    import numpy as np

    from springjax.dataset import ChunkedDataset, load_dataset

    data = load_dataset(path)
    meta = data.meta
    typer.echo(json.dumps({k: v for k, v in meta.items() if k not in ("settings", "chunks")}, indent=1))
    parts = data.chunks() if isinstance(data, ChunkedDataset) else [data]
    heights, sexes = [], []
    for part in parts:  # a chunk at a time
        heights.append(part.vertices[:, :, 1].max(axis=1))
        sexes.append(part.sex)
    stature, every_sex = np.concatenate(heights), np.concatenate(sexes)
    for s in ("female", "male"):
        m = every_sex == s
        if m.any():
            typer.echo(f"{s:>6}: {int(m.sum())} bodies, stature {stature[m].mean():.3f} ± {stature[m].std():.3f} m")


@scan_app.command("simulate")
def scan_simulate(
    dataset: Annotated[Path, typer.Option("--dataset", help="Dataset file to take the body from.")],
    index: Annotated[int, typer.Option("--index", help="Body index in the dataset.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output scan (.ply) — sidecars are written beside it.")],
    seed: Annotated[int, typer.Option(help="Scan seed (holes, noise, motion).")] = 0,
    kind: Annotated[str, typer.Option(help="points (a ~150k point cloud) or mesh (re-triangulated).")] = "points",
    n_points: Annotated[int, typer.Option(help="Samples of a point-cloud scan.")] = 150_000,
    noise_mm: Annotated[float, typer.Option(help="Gaussian noise, millimetres.")] = 1.0,
    outliers: Annotated[float, typer.Option(help="Fraction of outlier points.")] = 0.0,
) -> None:
    """Simulate a raw scan of one dataset body, with ground truth in the sidecars."""
    from springjax.dataset import ChunkedDataset, load_dataset
    from springjax.scans import ScanSettings, simulate_scan, write_scan

    _writable(out, "--out", (".ply",))
    _option(seed, "--seed", low=0, integer=True)
    _option(n_points, "--n-points", low=2000, integer=True)
    _option(noise_mm, "--noise-mm", low=0, high=50)
    _option(outliers, "--outliers", low=0, high=0.5)
    data = load_dataset(dataset)
    n = data.n if isinstance(data, ChunkedDataset) else len(data)
    if not 0 <= index < n:
        _fail(f"--index {index} is out of range: the dataset has {n} bodies (0..{n - 1})")
    if isinstance(data, ChunkedDataset):  # the chunk that holds the body
        start = 0
        for file, size in zip(data.files, data.sizes, strict=True):
            if index < start + size:
                body = load_dataset(file).vertices[index - start]  # type: ignore[union-attr]
                break
            start += size
    else:
        body = data.vertices[index]
    t0 = time.perf_counter()
    settings = ScanSettings(kind=kind, n_points=n_points, noise=noise_mm / 1000, outlier_fraction=outliers)
    scan = simulate_scan(body, seed=seed, settings=settings)
    write_scan(out, scan)
    typer.echo(
        f"wrote {out}: {len(scan.points)} points{'' if scan.faces is None else f', {len(scan.faces)} faces'}, "
        f"{len(scan.markers)} markers, holes {scan.meta['hole_fraction_of_surface']:.1%} of the surface "
        f"({time.perf_counter() - t0:.2f} s)"
    )


@app.command("measure")
def measure_cmd(
    mesh_file: Annotated[Path, typer.Argument(help="A body mesh (OBJ/PLY) in correspondence with the template.")],
    names: Annotated[
        list[str] | None, typer.Option("--names", "-n", help="Measurements (repeat); all by default.")
    ] = None,
    units: Annotated[str, typer.Option(help="Output unit for lengths: m, cm or mm.")] = "cm",
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Measure a body: the 23 semantic parameters and the tape-measure set."""
    import json

    import numpy as np
    import trimesh

    from springjax.measurements import MEASUREMENTS, PostureWarning, UndefinedMeasurementWarning, measure
    from springjax.units import LENGTH_UNITS

    if units not in LENGTH_UNITS:
        _fail(f"--units must be one of {', '.join(LENGTH_UNITS)}, got {units!r}")
    try:
        loaded = trimesh.load(mesh_file, process=False)
    except (ValueError, OSError) as err:
        _fail(f"could not read {mesh_file} as a mesh: {err}")
    if not isinstance(loaded, trimesh.Trimesh):
        _fail(f"{mesh_file} holds a {type(loaded).__name__}, not one body mesh: export the body alone")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PostureWarning)
        warnings.simplefilter("always", UndefinedMeasurementWarning)
        values = measure(np.asarray(loaded.vertices, dtype=np.float64), names or None)
    for w in caught:  # a posed body or an undefined measurement: one line each, as the CLI words them
        if issubclass(w.category, (PostureWarning, UndefinedMeasurementWarning)):
            typer.secho(f"warning: {w.message}", err=True)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    scale = 1.0 / LENGTH_UNITS[units]
    out = {k: round(float(v) * (scale if MEASUREMENTS[k].unit == "m" else 1.0), 3) for k, v in values.items()}
    if json_out:
        typer.echo(json.dumps({"units": {"length": units, "weight": "kg"}, "values": out}, indent=1))
        return
    for k, v in out.items():
        unit = units if MEASUREMENTS[k].unit == "m" else "kg"
        typer.echo(f"{k:<34} {v:10.2f} {unit}")


def _say(msg: str) -> None:
    typer.secho(f"  {msg} …", fg=typer.colors.BRIGHT_BLACK, err=True)


@app.command()
def train(
    dataset: Annotated[
        Path,
        typer.Option("--dataset", help="Dataset file or chunked folder (`springjax dataset build`); a folder streams."),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output model file (.npz).")],
    components: Annotated[int, typer.Option(help="PCA components.")] = 60,
    epsilon: Annotated[float, typer.Option(help="Geodesic threshold of the local mapping, metres.")] = 0.25,
) -> None:
    """Train a SPRING model (PCA, global and local mapping) on a dataset."""
    from springjax.model import SpringModel

    _writable(out, "--out", (".npz",))
    _option(components, "--components", low=1, integer=True)
    _option(epsilon, "--epsilon", low=0, low_open=True)
    t0 = time.perf_counter()
    model = SpringModel.train(dataset, n_components=components, epsilon=epsilon, on_progress=_say)
    model.save(out)
    typer.echo(
        f"wrote {out}: {model.info['n_bodies']} bodies, {model.info['n_components']} components "
        f"({time.perf_counter() - t0:.1f} s)"
    )


def _parse_change(text: str) -> tuple[str, float]:
    from springjax.units import parse_quantity

    if "=" not in text:
        _fail(f"--set takes NAME=VALUE (e.g. calf_circumference=+5cm), got {text!r}")
    name, value = text.split("=", 1)
    try:
        change, kind = parse_quantity(value)
    except ValueError:
        _fail(f"give a unit for {name}: e.g. {name}=+5cm (cm, mm, in or m), got {value!r}")
    if kind != "m":
        _fail(f"{name} is a length: give it in cm, mm, in or m, got {value!r}")
    return name.strip(), change


@app.command()
def reshape(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output mesh (.obj or .ply).")],
    set_: Annotated[list[str], typer.Option("--set", help="NAME=CHANGE, e.g. calf_circumference=+5cm (repeat).")],
    mapping: Annotated[str, typer.Option(help="local or global.")] = "local",
    model_path: Annotated[
        Path | None, typer.Option("--model", help="Model file; the default model if omitted.")
    ] = None,
) -> None:
    """Reshape the mean body by changing semantic parameters, and write the mesh."""
    import numpy as np

    from springjax import meshfiles
    from springjax.model import SpringModel, load_default_model

    _writable(out, "--out")
    if mapping not in ("local", "global"):
        _fail(f"--mapping must be local or global, got {mapping!r}")
    changes = dict(_parse_change(s) for s in set_)
    model = SpringModel.load(model_path) if model_path else load_default_model(on_progress=_say)
    v0 = model.generate(model.mean_parameters, mapping=mapping)
    v = model.reshape(None, changes, mapping=mapping)
    meshfiles.write_mesh(out, np.asarray(v), model.template.faces)
    d = model.measure(v) - model.measure(v0)
    typer.echo(f"wrote {out} ({mapping} mapping). Change in each semantic parameter (cm):")
    for name, x in zip(model.parameter_names, d, strict=True):
        typer.echo(f"  {name:<26} {100 * float(x):+7.2f}")


@app.command()
def export(
    glb: Annotated[Path | None, typer.Option("--glb", help="Write a rigged glTF 2.0 body (.glb).")] = None,
    mesh: Annotated[Path | None, typer.Option("--mesh", help="Write the posed body as a mesh (.obj or .ply).")] = None,
    pose: Annotated[str, typer.Option(help="A named pose (a_pose, t_pose, arms_down, walk, sit, wave).")] = "a_pose",
    poser: Annotated[str, typer.Option(help="For --mesh: lbs or scape.")] = "lbs",
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="NAME=CHANGE of the mean body, e.g. stature=+5cm (repeat).")
    ] = None,
    model_path: Annotated[
        Path | None, typer.Option("--model", help="Model file; the default model if omitted.")
    ] = None,
) -> None:
    """Export a body (the mean, or reshaped with --set) in a pose: rigged as glTF, or as a posed mesh."""
    import numpy as np

    from springjax import meshfiles
    from springjax import pose as posing
    from springjax.deformation import solver_for
    from springjax.export import write_glb
    from springjax.model import SpringModel, load_default_model
    from springjax.pose import EXAMPLE_POSES, example_pose
    from springjax.skeleton import skeleton_for

    if glb is None and mesh is None:
        _fail("give --glb FILE.glb and/or --mesh FILE.obj")
    if pose not in EXAMPLE_POSES:
        _fail(f"unknown pose {pose!r}; known: {', '.join(EXAMPLE_POSES)}")
    if poser not in ("lbs", "scape"):
        _fail(f"--poser is lbs or scape, got {poser!r}")
    if glb is not None:
        _writable(glb, "--glb", (".glb",))
    if mesh is not None:
        _writable(mesh, "--mesh")
    model = SpringModel.load(model_path) if model_path else load_default_model(on_progress=_say)
    changes = dict(_parse_change(s) for s in set_ or [])
    rest = model.reshape(None, changes) if changes else model.generate(model.mean_parameters)
    theta = example_pose(pose, model.template.part_names)
    if glb is not None:
        write_glb(glb, np.asarray(rest), model.template.faces, skeleton_for(model.template), theta)
        typer.echo(f"wrote {glb}: {model.template.n_vertices} vertices, 16 joints, pose {pose}")
    if mesh is not None:
        skeleton, t = skeleton_for(model.template), model.template
        th = np.asarray(theta, np.asarray(rest).dtype)
        if poser == "lbs":
            posed = posing.lbs(skeleton, rest, th)
        else:
            posed = posing.scape(skeleton, t, solver_for(t), rest, th)
        meshfiles.write_mesh(mesh, np.asarray(posed), t.faces)
        typer.echo(f"wrote {mesh}: pose {pose} by {poser}")


@app.command()
def register(
    scan: Annotated[Path, typer.Argument(help="A scan (.ply/.obj, sidecars read if present), or a folder of them.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output mesh (.obj/.ply); a folder when SCAN is one.")],
    model_path: Annotated[
        Path | None, typer.Option("--model", help="Model file for the coarse fit; the default model if omitted.")
    ] = None,
    no_model: Annotated[bool, typer.Option("--no-model", help="Free-form rounds from the template only.")] = False,
    units: Annotated[str | None, typer.Option(help="The scan's units if not metres: mm or cm.")] = None,
    up: Annotated[str | None, typer.Option(help="The scan's up axis if known: x, y, z or -x, -y, -z.")] = None,
    forward: Annotated[str | None, typer.Option(help="The way the body faces if known: x, y, z or signed.")] = None,
    write: Annotated[
        str, typer.Option(help="posed (as the scan stands), rest (in the template's pose) or both (NAME.rest.EXT too).")
    ] = "posed",
    retry_failed: Annotated[
        bool, typer.Option("--retry-failed", help="For a folder: register again the scans an earlier run failed on.")
    ] = False,
    workers: Annotated[
        int | None,
        typer.Option(help="For a folder: register on this many Ray worker processes (needs springjax[distributed])."),
    ] = None,
    address: Annotated[
        str | None,
        typer.Option(help="For a folder: a Ray cluster to run on (e.g. ray://head:10001); default: a local one."),
    ] = None,
) -> None:
    """Register the template to a raw scan (or every scan in a folder, resumably), with or without markers,
    in any pose and orientation; a folder on a distributed engine with --workers / --address."""
    import json

    import numpy as np
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from springjax import meshfiles
    from springjax.batch import register_many
    from springjax.model import SpringModel, load_default_model
    from springjax.registration import register as register_scan
    from springjax.template import load_template

    if write not in ("posed", "rest", "both"):
        _fail(f"--write must be posed, rest or both, got {write!r}")
    if not scan.exists():
        _fail(f"no scan file or folder at {scan}")
    if scan.is_dir():
        if out.exists() and not out.is_dir():
            _fail(f"--out {out} is a file; SCAN is a folder, so give a folder for the meshes")
        if workers is not None:
            _option(workers, "--workers", low=1, integer=True)
    else:
        if workers is not None or address is not None:
            _fail("--workers and --address are for a folder of scans; SCAN is one file")
        _writable(out, "--out")
    t = load_template()
    model = None if no_model else (SpringModel.load(model_path) if model_path else load_default_model(on_progress=_say))
    if scan.is_dir():
        columns = (
            TextColumn("scans"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.description}"),
        )
        with Progress(*columns) as bar:
            task = bar.add_task("", total=None)

            def show(i: int, n: int, msg: str) -> None:
                bar.update(task, completed=i, total=n, description=msg)

            with _executor(workers, address, bar.console.print) as executor:
                paths = register_many(
                    t, scan, out, model=model, units=units, up=up, forward=forward, write=write,
                    retry_failed=retry_failed, on_progress=show, executor=executor,
                )  # fmt: skip
        failed = [p.name for p in sorted(out.glob("*.registration.json")) if not json.loads(p.read_text())["success"]]
        typer.echo(f"{len(paths)} meshes in {out}" + (f"; failed: {', '.join(failed)}" if failed else ""))
        return
    res = register_scan(t, scan, model=model, units=units, up=up, forward=forward, on_progress=_say)
    if write == "both":
        rest_out = out.with_name(out.stem + ".rest" + out.suffix)
        meshfiles.write_mesh(rest_out, res.rest_vertices, t.faces)
        typer.echo(f"wrote {rest_out}: the body in the template's pose")
    meshfiles.write_mesh(out, res.rest_vertices if write == "rest" else res.vertices, t.faces)
    fit = res.residuals[res.data_driven] * (1000 if units is None else 1)
    typer.echo(
        f"wrote {out} in {res.seconds:.1f} s: {res.data_driven.mean():.0%} of the vertices on data, "
        f"surface distance median {np.median(fit):.2f} / p95 {np.percentile(fit, 95):.2f}"
        + (" mm" if units is None else f" {units}")
    )
    if write == "posed":  # measurements are defined standing, in the template's pose
        typer.echo("  it stands as the scan does: to measure it, write it in the template's pose too (--write both)")
    if not res.success:
        _fail(res.message)


def _executor(workers: int | None, address: str | None, say):
    """A started :class:`~springjax.distributed.RayExecutor` when ``--workers`` or ``--address``
    is given, else ``None`` (work in this process); a context manager either way."""
    import contextlib

    if workers is None and address is None:
        return contextlib.nullcontext()
    from springjax.distributed import RayExecutor

    @contextlib.contextmanager
    def started():
        with RayExecutor(workers, address=address) as ex:
            say(f"{ex.workers} workers on Ray, started in {ex.startup_seconds:.1f} s")
            yield ex

    return started()


def _parse_value(name: str, text: str) -> float:
    """'178cm' / '1780mm' / '1.78m' / '70in' / '72kg' / '160lb' -> metres or kilograms."""
    from springjax.measurements import MEASUREMENTS, resolve_names
    from springjax.units import parse_quantity

    flag = f"--{name.replace('_', '-')}"
    try:
        value, kind = parse_quantity(text)
    except ValueError:
        _fail(f"{flag} needs a number with a unit (e.g. 178cm, 72kg), got {text!r}")
    expected = MEASUREMENTS[resolve_names(name)[0]].unit
    if kind != expected:
        _fail(f"{flag} is in {'kilograms' if expected == 'kg' else 'metres'}: give it as e.g. "
              f"{'72kg or 160lb' if expected == 'kg' else '178cm or 70in'}, got {text!r}")  # fmt: skip
    return value


_TOLERANCE_HELP = (
    "How far each tape may be off, e.g. 5mm for tapes taken by hand (default 1 mm: every target exact); "
    "weight keeps 0.1 kg."
)


def _parse_tolerance(text: str | None) -> float | None:
    """``--tolerance 5mm`` -> 0.005 (metres); ``None`` where not given."""
    from springjax.units import parse_quantity

    if text is None:
        return None
    try:
        value, kind = parse_quantity(text)
    except ValueError:
        _fail(f"--tolerance needs a length with a unit (e.g. 5mm), got {text!r}")
    if kind != "m" or not 0 < value < 0.5:
        _fail(f"--tolerance is a length between 0 and 50 cm (e.g. 5mm), got {text!r}")
    return value


def _render_png(path: Path, bodies: list, faces, titles: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from springjax.render import render_views

    fig, axes = plt.subplots(1, 2 * len(bodies), figsize=(3.2 * 2 * len(bodies), 5.5))
    for i, (v, title) in enumerate(zip(bodies, titles, strict=True)):
        render_views(axes[2 * i : 2 * i + 2], np.asarray(v), faces)
        axes[2 * i].set_title(f"{title} (front)", fontsize=8)
        axes[2 * i + 1].set_title("side", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


_FIT_OPTIONS = (
    "stature", "chest", "underbust", "waist", "hips", "neck", "thigh", "calf", "ankle", "upper_arm", "wrist",
    "inseam", "arm_length", "weight",
)  # fmt: skip


@app.command()
def fit(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output mesh (.obj or .ply).")],
    stature: Annotated[str | None, typer.Option(help="e.g. 178cm")] = None,
    chest: Annotated[str | None, typer.Option(help="chest / bust circumference")] = None,
    underbust: Annotated[str | None, typer.Option()] = None,
    waist: Annotated[str | None, typer.Option(help="natural waist circumference")] = None,
    hips: Annotated[str | None, typer.Option(help="maximum hip circumference")] = None,
    neck: Annotated[str | None, typer.Option()] = None,
    thigh: Annotated[str | None, typer.Option()] = None,
    calf: Annotated[str | None, typer.Option()] = None,
    ankle: Annotated[str | None, typer.Option()] = None,
    upper_arm: Annotated[str | None, typer.Option()] = None,
    wrist: Annotated[str | None, typer.Option()] = None,
    inseam: Annotated[str | None, typer.Option()] = None,
    arm_length: Annotated[str | None, typer.Option()] = None,
    weight: Annotated[str | None, typer.Option(help="e.g. 72kg")] = None,
    model_path: Annotated[
        Path | None, typer.Option("--model", help="Model file; the default model if omitted.")
    ] = None,
    png: Annotated[bool, typer.Option("--png", help="Also write a front and side render beside the mesh.")] = False,
    tolerance: Annotated[str | None, typer.Option(help=_TOLERANCE_HELP)] = None,
) -> None:
    """Fit a body to tape measurements; print target / achieved / error and write the mesh (and a PNG with --png)."""
    import numpy as np

    from springjax import meshfiles
    from springjax.fitting import fit_measurements
    from springjax.model import SpringModel, load_default_model

    given = dict(
        zip(
            _FIT_OPTIONS,
            (
                stature,
                chest,
                underbust,
                waist,
                hips,
                neck,
                thigh,
                calf,
                ankle,
                upper_arm,
                wrist,
                inseam,
                arm_length,
                weight,
            ),
            strict=True,
        )
    )
    targets = {k: _parse_value(k, v) for k, v in given.items() if v is not None}
    if not targets:
        _fail("give at least one measurement, e.g. --stature 178cm --waist 86cm")
    tol = _parse_tolerance(tolerance)
    _writable(out, "--out")
    model = SpringModel.load(model_path) if model_path else load_default_model(on_progress=_say)
    result = fit_measurements(model, targets, tolerances=tol)
    meshfiles.write_mesh(out, np.asarray(result.vertices), model.template.faces)
    if png:
        _render_png(out.with_suffix(".png"), [result.vertices], model.template.quads, ["fitted body"])
    typer.echo(result.table(targets))
    if bool(result.implausible):
        typer.secho(
            f"warning: this body lies beyond the training population (a measurement outside its range, or "
            f"{float(result.prior_distance):.1f} sd from its mean): its shape is the model's extrapolation",
            err=True,
        )
    if not bool(result.success):
        typer.secho(f"warning: {result.message}", err=True)
    if result.may_be_tape_error(tol):
        typer.secho(
            "hint: if these tapes were taken by hand, give their error (e.g. --tolerance 5mm): "
            "taken as exact, their errors bend the body",
            err=True,
        )
    typer.echo(f"wrote {out}" + (f" and {out.with_suffix('.png')}" if png else ""))


@app.command("fit-table")
def fit_table_cmd(
    people: Annotated[
        Path, typer.Argument(help="A .csv or .parquet table: a row per person, a column per measurement.")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="The fits: .parquet or .csv.")],
    units: Annotated[
        str | None, typer.Option(help="Length unit of columns whose header names none (m, cm, mm, in); default m.")
    ] = None,
    weight_units: Annotated[str, typer.Option(help="Weight unit where the header names none (kg, lb).")] = "kg",
    keep: Annotated[
        list[str] | None, typer.Option(help="A column to copy to the output (repeatable); default: an 'id' column.")
    ] = None,
    meshes: Annotated[Path | None, typer.Option(help="A folder for one .obj per fitted person.")] = None,
    chunk: Annotated[int, typer.Option(help="People per chunk (the unit of resuming and of a worker's task).")] = 512,
    workers: Annotated[
        int | None, typer.Option(help="Fit on this many Ray worker processes (needs springjax[distributed]).")
    ] = None,
    address: Annotated[
        str | None, typer.Option(help="A Ray cluster to run on (e.g. ray://head:10001); default: a local one.")
    ] = None,
    model_path: Annotated[
        Path | None, typer.Option("--model", help="Model file; the default model if omitted.")
    ] = None,
    tolerance: Annotated[str | None, typer.Option(help=_TOLERANCE_HELP)] = None,
) -> None:
    """Fit a body to every person of a table of tape measurements (resumably; a bad row is reported in its output
    row); write fitted parameters, achieved values, residuals, flags and predicted measurements with uncertainties."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from springjax.model import SpringModel, load_default_model
    from springjax.tables import fit_table

    if not people.is_file():
        _fail(f"no table at {people}")
    _writable(out, "--out", (".parquet", ".pq", ".csv"))
    _option(chunk, "--chunk", low=1, integer=True)
    if workers is not None:
        _option(workers, "--workers", low=1, integer=True)
    tol = _parse_tolerance(tolerance)
    model = SpringModel.load(model_path) if model_path else load_default_model(on_progress=_say)
    columns = (TextColumn("people"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns) as bar:
        task = bar.add_task("", total=None)
        with _executor(workers, address, bar.console.print) as executor:
            fit_table(
                model, people, out, units=units, weight_units=weight_units, keep=keep or None, meshes=meshes,
                chunk=chunk, executor=executor, on_progress=lambda d, n: bar.update(task, completed=d, total=n),
                options=None if tol is None else {"tolerances": tol},
            )  # fmt: skip
    import pyarrow.parquet as pq

    if out.suffix.lower() == ".csv":
        import pyarrow.csv as pcsv

        result = pcsv.read_csv(out).select(["error", "success", "implausible"])
    else:
        result = pq.read_table(out, columns=["error", "success", "implausible"])
    errors = sum(bool(e) for e in result.column("error").to_pylist())
    fitted = result.num_rows - errors
    implausible = sum(result.column("implausible").to_pylist())
    typer.echo(
        f"wrote {out}: {fitted} of {result.num_rows} people fitted ({implausible} implausible), {errors} bad rows"
    )


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path("springjax-demo"),
    model_path: Annotated[
        Path | None, typer.Option("--model", help="Model file; the default model if omitted.")
    ] = None,
) -> None:
    """The main job: build/load the default model, reshape the mean body, fit a body, write it all."""
    import json

    import numpy as np

    from springjax import meshfiles
    from springjax.fitting import fit_measurements
    from springjax.model import load_default_model

    t0 = time.perf_counter()
    from springjax.model import SpringModel

    typer.echo("springjax demo: loading the model (the default one is built on first use: ~1-2 min) …")
    model = SpringModel.load(model_path) if model_path else load_default_model(on_progress=_say)
    out.mkdir(parents=True, exist_ok=True)
    faces = model.template.faces
    f = model.mean_parameters
    mean_body = model.generate(f)
    rows = {}
    bodies: list = [mean_body]
    titles = ["mean body"]
    for mp in ("local", "global"):
        v = model.reshape(f, {"calf_circumference": 0.05}, mapping=mp)
        meshfiles.write_mesh(out / f"calf_plus_5cm_{mp}.obj", np.asarray(v), faces)
        d = np.asarray(model.measure(v) - model.measure(model.generate(f, mapping=mp))) * 100
        rows[mp] = {n: round(float(x), 3) for n, x in zip(model.parameter_names, d, strict=True)}
        bodies.append(v)
        titles.append(f"+5 cm calf, {mp}")
    meshfiles.write_mesh(out / "mean_body.obj", np.asarray(mean_body), faces)
    targets = {"stature": 1.78, "chest_circumference": 1.00, "natural_waist_circumference": 0.86,
               "hip_circumference": 1.02}  # fmt: skip
    unstated = ("weight", "inside_leg_length", "arm_length")  # a few predictions, not all (each compiles)
    fitted = fit_measurements(model, targets, uncertainty_for=unstated)
    meshfiles.write_mesh(out / "fitted_body.obj", np.asarray(fitted.vertices), faces)
    bodies.append(fitted.vertices)
    titles.append("fitted to 4 measurements")
    _render_png(out / "demo.png", bodies, model.template.quads, titles)  # quads: half the polygons
    table = fitted.table(targets) + "\npredicted, not given:"
    for name in unstated:
        value, sd = float(fitted.predicted[name]), float(fitted.uncertainty[name])
        shown = f"{value:.1f} ± {sd:.1f} kg" if name == "weight" else f"{100 * value:.1f} ± {100 * sd:.1f} cm"
        table += f"\n  {name:<32} {shown}"
    (out / "fit_table.txt").write_text(table + "\n")
    (out / "table2_calf_plus_5cm_cm.json").write_text(json.dumps(rows, indent=1))
    typer.echo("\n+5 cm calf circumference on the mean body (change in cm):")
    for name in ("calf_circumference", "thigh_circumference", "forearm_length", "chest_breadth", "waist_breadth"):
        typer.echo(f"  {name:<22} local {rows['local'][name]:+6.2f}   global {rows['global'][name]:+6.2f}")
    typer.echo("\nFitted to four tape measurements:\n" + table)
    typer.echo(f"\nwrote meshes, tables and demo.png to {out.resolve()} ({time.perf_counter() - t0:.1f} s)")


@app.command("app")
def app_cmd(
    port: Annotated[int, typer.Option(help="The port (the next free one if it is taken).")] = 8080,
    host: Annotated[
        str, typer.Option(help="Listen on this address; 0.0.0.0 serves the network, not just this machine.")
    ] = "127.0.0.1",
    model_path: Annotated[
        Path | None, typer.Option("--model", help="Model file; the default model if omitted.")
    ] = None,
) -> None:
    """Serve a local web page to fit a body to measurements, reshape it, pose it and download it."""
    from springjax.model import SpringModel, load_default_model

    _option(port, "--port", low=1, high=65535, integer=True)
    model = SpringModel.load(model_path) if model_path else load_default_model(on_progress=_say)
    from springjax import app as page  # viser, only for this command

    served = page.serve(model, host=host, port=port)
    typer.echo(f"springjax app: open {served.url} in a browser (Ctrl-C stops)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        served.stop()
