"""Fit a table of people: one row per person, one column per tape measurement.

A fit-tech service or a sizing survey has its people in a table (CSV or Parquet), each row
the measurements one person gave, some cells empty. :func:`fit_table` fits every row with
:class:`springjax.Fitter` (rows that give the same measurements share one batched call; every
set shares the one compiled solve) and writes one output row per person: the fitted semantic
parameters, each target's achieved value and residual, the predicted unstated measurements
with their Gauss–Newton uncertainties, and the ``missed`` / ``implausible`` flags. A bad row
(a cell that is not a number, a value no body has, no measurement at all) is reported in its
output row (``error``) and never stops the run.

The rows are fitted in chunks; each chunk's output is written (atomically) into a parts
folder beside the output as soon as it is done, so an interrupted run resumes with the chunks
that are left, and the output file is assembled from the parts at the end. With an
``executor`` (:class:`springjax.distributed.RayExecutor`) the chunks are fitted on its
workers. Files are read and written by Apache Arrow (pyarrow, the ``[tables]`` extra).

Column names are measurement names or aliases (``springjax.MEASUREMENTS``), with the unit
in the header (``stature [cm]``, ``chest (cm)``, ``stature_cm``, ``weight [lb]``), or for
every length column by ``units=`` (and ``weight_units=``); a cell may also carry its unit
(``178cm``). The output is in metres and kilograms.
"""

import hashlib
import json
import math
import os
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from .errors import InputError
from .fitting import Fitter
from .measurements import MEASUREMENTS, TAPE_MEASURES, resolve_names
from .meshfiles import write_mesh
from .model import SpringModel, load_default_model
from .store import atomic_write_bytes, content_hash
from .units import LENGTH_UNITS, MASS_UNITS, PLAUSIBLE, parse_quantity, unit_hint

if TYPE_CHECKING:
    import pyarrow as pa

    from .distributed import RayExecutor

__all__ = ["People", "fit_people", "fit_table", "read_people"]

FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
"""The table files read and written, by suffix."""

CHUNK = 512
"""People per chunk: the unit of work of an executor, and of resuming."""

_HEADER_UNIT = re.compile(r"^(?P<name>.+?)\s*(?:\[(?P<a>[^\]]*)\]|\((?P<b>[^)]*)\))$")
_MISSING = {"", "na", "nan", "n/a", "none", "null", "-"}


class People(NamedTuple):
    """A table of people's measurements, checked and in SI units (:func:`read_people`).

    Attributes:
        names: the canonical measurement name of each measurement column.
        values: (n, T) float64, metres / kilograms; NaN where a person gave no value.
        errors: per person, why the row cannot be fitted (``""`` where it can).
        kept: the columns copied through to the output (a ``pyarrow.Table``, n rows).
        source: the file read (``None`` for a table given in memory).
    """

    names: tuple[str, ...]
    values: np.ndarray
    errors: list[str]
    kept: Any
    source: Path | None


def read_people(
    source: "str | os.PathLike | pa.Table",
    *,
    units: str | None = None,
    weight_units: str = "kg",
    keep: Sequence[str] | None = None,
) -> People:
    """Read a table of people's tape measurements (CSV, Parquet, or a ``pyarrow.Table``).

    Each column is a measurement (a name or alias of ``springjax.MEASUREMENTS``; its unit in
    the header as ``name [cm]``, ``name (cm)`` or ``name_cm``, else ``units`` for lengths and
    ``weight_units`` for weight, else metres and kilograms), or one of ``keep``, copied to the
    output unchanged (default: a column named ``id``, if there is one). Empty cells are not
    stated; a cell may carry its own unit (``178cm``).

    Raises:
        InputError: the file cannot be read; a column is neither a measurement nor kept; two
            columns name one quantity; a column's values are in another unit than it says (most
            of them implausible for a body in that unit, plausible in another one).

    A row with a bad cell is not an error here: ``People.errors`` says what is wrong with it.

    Example:
        >>> import pyarrow as pa
        >>> p = read_people(pa.table({"id": ["a", "b"], "stature [cm]": [178.0, None], "waist": ["86cm", "x"]}))
        >>> p.names, p.values[0].round(3).tolist(), p.errors
        (('stature', 'natural_waist_circumference'), [1.78, 0.86], ['', "waist: 'x' is not a number"])
    """
    import pyarrow as pa  # noqa: PLC0415 (optional: the [tables] extra)

    if units is not None and units not in LENGTH_UNITS:
        raise InputError(f"units must be one of {sorted(LENGTH_UNITS)}, got {units!r}")
    if weight_units not in MASS_UNITS:
        raise InputError(f"weight_units must be one of {sorted(MASS_UNITS)}, got {weight_units!r}")
    path = None
    if isinstance(source, pa.Table):
        table = source
    else:
        path = Path(source)
        table = _read(path)
    headers = list(table.column_names)
    if len(set(headers)) != len(headers):
        raise InputError(f"the table has repeated column names: {sorted({h for h in headers if headers.count(h) > 1})}")
    keep = [h for h in headers if h.strip().lower() == "id"] if keep is None else list(keep)
    missing_keep = [k for k in keep if k not in headers]
    if missing_keep:
        raise InputError(f"keep names columns the table does not have: {missing_keep} (it has {headers})")
    measured: list[tuple[str, tuple[str, float]]] = []
    unknown: list[str] = []
    for h in headers:
        if h in keep:
            continue
        parsed = _measurement_column(h, units, weight_units)
        if parsed is None:
            unknown.append(h)
        else:
            measured.append((h, parsed))
    if unknown:
        raise InputError(
            f"columns {unknown} are not measurements (springjax.MEASUREMENTS lists them, aliases too; "
            f"a unit goes in the header as 'stature [cm]'); to copy such a column to the output, keep it "
            f"(keep=[...], --keep NAME)"
        )
    if not measured:
        raise InputError(f"the table has no measurement columns (its columns: {headers})")
    seen: dict[str, str] = {}
    for header, (name, _) in measured:  # two targets on one quantity contradict each other
        if name in seen:
            raise InputError(f"columns {seen[name]!r} and {header!r} are names of one measurement, {name}: keep one")
        seen[name] = header
    n = table.num_rows
    values = np.full((n, len(measured)), np.nan)
    problems: list[list[str]] = [[] for _ in range(n)]
    for j, (header, (name, factor)) in enumerate(measured):
        values[:, j] = _column_values(table.column(header).to_pylist(), header, factor, problems)
        _check_column_unit(values[:, j], header, name, factor)
    for j, (header, (name, factor)) in enumerate(measured):
        kind = MEASUREMENTS[name].unit
        lo, hi = PLAUSIBLE[kind]
        unit = next(u for u, f in (LENGTH_UNITS if kind == "m" else MASS_UNITS).items() if f == factor)
        for i in np.flatnonzero(np.isfinite(values[:, j]) & ((values[:, j] < lo) | (values[:, j] > hi))):
            # in the column's own unit, with a hint of the unit it looks like where that is SI
            problems[i].append(
                f"{header} = {values[i, j] / factor:g} {unit} is outside the plausible range "
                f"[{lo / factor:g}, {hi / factor:g}] {unit}."
                + (unit_hint(float(values[i, j]), kind) if factor == 1 else "")
            )
    for i in np.flatnonzero(~np.isfinite(values).any(axis=1)):
        if not problems[i]:
            problems[i].append("no measurements given")
    errors = ["; ".join(p) for p in problems]
    values[np.array([bool(e) for e in errors], bool)] = np.nan
    kept = table.select(keep) if keep else pa.table({})
    return People(tuple(p[0] for _, p in measured), values, errors, kept, path)


def fit_people(
    model: SpringModel,
    names: Sequence[str],
    values: np.ndarray,
    errors: Sequence[str],
    options: Mapping[str, Any] | None = None,
) -> dict:
    """The fits of a block of people (rows of :class:`People`), as output columns.

    Rows that give the same measurements are fitted together, by one :class:`~springjax.Fitter`
    call (``Fitter(model, those names, **options)``); rows with an error are not fitted.
    Returns ``{column: (n,) array}`` with the columns of :func:`output_columns` (less ``row``),
    plus ``"vertices"``: (n, V, 3) float32 (NaN for rows not fitted).
    """
    names = tuple(names)
    values = np.asarray(values, np.float64)
    n = len(values)
    options = dict(options or {})
    cols = {c: _empty(n, kind) for c, kind in _schema(model, names, options)}
    cols["error"][:] = list(errors)
    vertices = np.full((n, model.template.vertices.shape[0], 3), np.nan, np.float32)
    given = np.isfinite(values)
    fit_rows = np.flatnonzero(np.array([not e for e in errors], bool) & given.any(axis=1))
    masks = {tuple(m) for m in given[fit_rows]}
    for mask in sorted(masks):
        rows = fit_rows[(given[fit_rows] == np.array(mask)).all(axis=1)]
        targets = [nm for nm, g in zip(names, mask, strict=True) if g]
        cols_of = [j for j, g in enumerate(mask) if g]
        try:
            fit = Fitter(model, targets, **options)(
                {nm: values[rows, j] for nm, j in zip(targets, cols_of, strict=True)}
            )
        except Exception as err:  # a set of targets the fitter refuses fails its rows, not the table
            cols["error"][rows] = f"{type(err).__name__}: {err}"
            continue
        vertices[rows] = fit.vertices
        cols["success"][rows] = fit.success
        cols["implausible"][rows] = fit.implausible
        cols["prior_distance"][rows] = fit.prior_distance
        cols["steps"][rows] = fit.steps
        for k, p in enumerate(model.parameter_names):
            cols[f"parameter.{p}"][rows] = fit.parameters[:, k]
        for nm, j in zip(targets, cols_of, strict=True):
            cols[f"{nm}.target"][rows] = values[rows, j]
            cols[nm][rows] = fit.achieved[nm]
            cols[f"{nm}.residual"][rows] = fit.residuals[nm]
        for k, r in enumerate(rows):
            cols["missed"][r] = ",".join(nm for nm in targets if fit.missed[nm][k])
        for nm in fit.predicted:
            if nm in cols:
                cols[nm][rows] = fit.predicted[nm]
                cols[f"{nm}.sd"][rows] = fit.uncertainty[nm]
    cols["vertices"] = vertices
    return cols


def output_columns(model: SpringModel, names: Sequence[str], options: Mapping[str, Any] | None = None) -> list[str]:
    """The columns :func:`fit_table` writes after the kept ones, for a table of ``names``
    fitted with ``options``.

    ``row`` (the input row, from 0), ``error`` (why the row was not fitted, else ``""``),
    ``success`` (the solver converged), ``missed`` (the targets missed by more than their
    tolerance, comma-separated), ``implausible``, ``prior_distance``, ``steps``,
    ``parameter.NAME`` for the 23 semantic parameters, then per measurement of the table and
    of the predicted set (``options["uncertainty_for"]``, by default the tape set): ``NAME``
    (the fitted body's value: achieved for a target, predicted otherwise), and for the table's
    columns ``NAME.target`` and ``NAME.residual``, and for the predicted set ``NAME.sd`` (the
    prediction's uncertainty, where the row did not give it). Metres and kilograms.
    """
    return ["row", *(c for c, _ in _schema(model, tuple(names), dict(options or {})))]


def fit_table(
    model: SpringModel | None,
    source: "str | os.PathLike | pa.Table",
    out: str | os.PathLike,
    *,
    units: str | None = None,
    weight_units: str = "kg",
    keep: Sequence[str] | None = None,
    meshes: str | os.PathLike | None = None,
    chunk: int = CHUNK,
    options: Mapping[str, Any] | None = None,
    executor: "RayExecutor | None" = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Fit a body to every row of a table of people, and write the fits as a table.

    Args:
        model: a :class:`~springjax.SpringModel` (``None``: the default model).
        source: a ``.csv`` or ``.parquet`` file (or a ``pyarrow.Table``), read by
            :func:`read_people` with ``units``, ``weight_units`` and ``keep``.
        out: the output file, ``.parquet`` or ``.csv``: the kept columns, then
            :func:`output_columns`, one row per input row in the input's order.
        meshes: a folder for one mesh per fitted person, ``ID.obj`` (``ID`` from the first
            kept column where its values are distinct, else ``row-N``); the output's ``mesh``
            column names it.
        chunk: people per chunk (the unit of resuming and of an executor's work).
        options: :class:`~springjax.Fitter`'s settings for every fit (``tolerances``,
            ``prior_weight``, ``n_residual``, ``residual_scale``, ``mapping``, ``max_steps``,
            ``uncertainty_for``); the defaults where not given.
        executor: a started :class:`~springjax.distributed.RayExecutor`: the chunks are
            fitted on its workers (each loads the model once); ``None`` fits here.
        on_progress: ``on_progress(people done, people)`` after each chunk.

    Work is kept in ``OUT.parts/`` (one file per chunk, written atomically) until the output
    is written, so a run that is interrupted resumes with the chunks left; the parts of a
    different input, model or settings are discarded. The output is written atomically and
    the parts folder then removed.

    Returns:
        The output path.

    Example::

        fit_table(sj.load_default_model(), "people.csv", "fits.parquet", units="cm")
    """
    import pyarrow as pa  # noqa: PLC0415 (optional: the [tables] extra)

    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise InputError(f"out must end in {', '.join(FORMATS)}, got {out}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise InputError(f"chunk must be a positive whole number, got {chunk!r}")
    people = read_people(source, units=units, weight_units=weight_units, keep=keep)
    model = load_default_model() if model is None else model
    if not isinstance(model, SpringModel):
        raise InputError(f"model must be a SpringModel or None, got {type(model).__name__}")
    n = len(people.values)
    if n == 0:
        raise InputError(f"the table {people.source or ''} has no rows: no one to fit")
    options = dict(options or {})
    if "uncertainty_for" in options and options["uncertainty_for"] is not None:
        options["uncertainty_for"] = resolve_names(options["uncertainty_for"])
    clash = set(people.kept.column_names) & {*output_columns(model, people.names, options), "mesh"}
    if clash:
        raise InputError(f"kept columns {sorted(clash)} have the names of output columns: rename them")
    mesh_dir = None if meshes is None else Path(meshes)
    mesh_names = _mesh_names(people) if mesh_dir is not None else None
    parts = out.with_name(out.name + ".parts")
    job = _job(model, people, chunk, mesh_dir, options)
    _open_parts(parts, job)
    starts = list(range(0, n, chunk))
    todo = [lo for lo in starts if not (parts / _part_name(lo)).is_file()]
    done = n - sum(min(chunk, n - lo) for lo in todo)
    if on_progress:
        on_progress(done, n)
    shared = (model, people.names, options, mesh_dir is not None)
    items = [(lo, people.values[lo : lo + chunk], people.errors[lo : lo + chunk]) for lo in todo]
    if executor is None:
        outcomes: Any = ((k, True, _fit_chunk(shared, item)) for k, item in enumerate(items))
    else:
        outcomes = executor.map(_fit_chunk, items, shared)
    for k, ok, value in outcomes:
        lo = items[k][0]
        m = len(items[k][1])
        if not ok:  # the chunk's worker died (or the fit broke): its rows say so, the run goes on
            value = fit_people(model, people.names, np.full((m, len(people.names)), np.nan), [value] * m, options)
        cols = value
        vertices = cols.pop("vertices", None)  # sent back only where meshes are written
        mesh_col = _empty(m, object)
        if mesh_dir is not None and mesh_names is not None and vertices is not None:
            mesh_dir.mkdir(parents=True, exist_ok=True)
            for r in range(m):
                if np.isfinite(vertices[r]).all():
                    path = mesh_dir / f"{mesh_names[lo + r]}.obj"
                    write_mesh(path, vertices[r], model.template.faces)
                    mesh_col[r] = str(path)
        part = {k: people.kept.column(k).slice(lo, m) for k in people.kept.column_names}
        part["row"] = pa.array(np.arange(lo, lo + m, dtype=np.int64))
        for c, kind in _schema(model, people.names, options):
            part[c] = pa.array(cols[c].astype(_ARROW_KIND[kind]))
        if mesh_dir is not None:
            part["mesh"] = pa.array(mesh_col.astype(str))
        atomic_write_bytes(parts / _part_name(lo), _table_bytes(pa.table(part), "parquet"))
        done += m
        if on_progress:
            on_progress(done, n)
    _assemble(parts, starts, out)
    shutil.rmtree(parts, ignore_errors=True)
    return out


_ARROW_KIND = {"float": np.float64, bool: bool, np.int32: np.int32, object: str}


def _empty(n: int, kind: Any) -> np.ndarray:
    """An output column of ``n`` rows before any fit: NaN, False, 0 or ``""``."""
    if kind == "float":
        return np.full(n, np.nan)
    if kind is object:
        return np.full(n, "", object)
    return np.zeros(n, kind)


def _schema(model: SpringModel, names: tuple[str, ...], options: dict) -> list[tuple[str, Any]]:
    """(column, kind) of a fit's output columns; kind: ``"float"``, ``bool``, ``np.int32``
    or ``object`` (text)."""
    cols: list[tuple[str, Any]] = [
        ("error", object),
        ("success", bool),
        ("missed", object),
        ("implausible", bool),
        ("prior_distance", "float"),
        ("steps", np.int32),
    ]
    cols += [(f"parameter.{p}", "float") for p in model.parameter_names]
    spread = options.get("uncertainty_for")
    spread = TAPE_MEASURES if spread is None else resolve_names(spread)
    for nm in dict.fromkeys((*names, *spread)):
        cols.append((nm, "float"))
        if nm in names:
            cols += [(f"{nm}.target", "float"), (f"{nm}.residual", "float")]
        if nm in spread:
            cols.append((f"{nm}.sd", "float"))
    return cols


def _fit_chunk(shared: tuple, item: tuple) -> dict:
    """One chunk's fits, where it runs (here, or on an executor's worker)."""
    model, names, options, want_meshes = shared
    _, values, errors = item
    cols = fit_people(model, names, values, errors, options)
    if not want_meshes:  # only the meshes read the vertices: they are not sent back
        del cols["vertices"]
    return cols


def _read(path: Path) -> "pa.Table":
    """The table in a CSV or Parquet file, every CSV column as text (the cells are parsed by
    :func:`_column_values`, so that one bad cell is that row's problem, not the file's)."""
    import pyarrow as pa  # noqa: PLC0415 (optional: the [tables] extra)
    import pyarrow.csv as pcsv  # noqa: PLC0415 (optional: the [tables] extra)
    import pyarrow.parquet as pq  # noqa: PLC0415 (optional: the [tables] extra)

    kind = FORMATS.get(path.suffix.lower())
    if kind is None:
        raise InputError(f"a table of people must be .csv or .parquet, got {path}")
    if not path.is_file():
        raise InputError(f"no table at {path}")
    try:
        if kind == "parquet":
            return pq.read_table(path)
        with pcsv.open_csv(path) as reader:
            header = reader.schema.names
        return pcsv.read_csv(path, convert_options=pcsv.ConvertOptions(column_types=dict.fromkeys(header, pa.string())))
    except (pa.ArrowException, OSError) as err:
        raise InputError(f"{path} is not a readable {kind} table: {err}") from err


def _measurement_column(header: str, units: str | None, weight_units: str) -> tuple[str, float] | None:
    """(canonical name, SI factor) of a measurement column's header, or ``None``."""
    text, unit = header.strip(), None
    match = _HEADER_UNIT.match(text)
    if match:
        text, unit = match["name"], (match["a"] if match["a"] is not None else match["b"]).strip().lower()
    candidates = [(text, unit)]
    if unit is None and "_" in text:
        stem, _, suffix = text.rpartition("_")
        if suffix.lower() in LENGTH_UNITS or suffix.lower() in MASS_UNITS:
            candidates.append((stem, suffix.lower()))
    for name, unit in candidates:
        try:
            (canon,) = resolve_names(name)
        except ValueError:
            continue
        kind = MEASUREMENTS[canon].unit
        table = LENGTH_UNITS if kind == "m" else MASS_UNITS
        if unit is None:
            unit = (units or "m") if kind == "m" else weight_units
        if unit not in table:
            raise InputError(f"column {header!r}: {canon} is in {kind}-type units ({', '.join(table)}), got {unit!r}")
        return canon, table[unit]
    return None


def _column_values(cells: list, header: str, factor: float, problems: list[list[str]]) -> np.ndarray:
    """A column's cells in SI units (NaN where empty); a cell that is not a number is noted in
    its row's ``problems`` and NaN."""
    out = np.full(len(cells), np.nan)
    for i, cell in enumerate(cells):
        if cell is None:
            continue
        if isinstance(cell, int | float) and not isinstance(cell, bool):
            out[i] = float(cell) * factor if math.isfinite(cell) else np.nan
            continue
        text = str(cell).strip()
        if text.lower() in _MISSING:
            continue
        try:
            out[i] = float(text) * factor
        except ValueError:
            try:
                out[i] = parse_quantity(text)[0]
            except ValueError:
                problems[i].append(f"{header}: {text!r} is not a number")
                continue
        if not math.isfinite(out[i]):
            problems[i].append(f"{header}: {text!r} is not a finite number")
            out[i] = np.nan
    return out


def _check_column_unit(values: np.ndarray, header: str, name: str, factor: float) -> None:
    """Raise where most of a column's values are implausible in its unit but plausible in
    another: the unit is wrong for the whole column, not for a row."""
    given = values[np.isfinite(values)]
    if len(given) == 0:
        return
    kind = MEASUREMENTS[name].unit
    lo, hi = PLAUSIBLE[kind]
    if np.mean((given >= lo) & (given <= hi)) >= 0.5:
        return
    table = LENGTH_UNITS if kind == "m" else MASS_UNITS
    raw = np.median(given) / factor
    fits = [u for u, f in table.items() if lo <= raw * f <= hi]
    if fits:
        raise InputError(
            f"column {header!r} looks like it is in {' or '.join(fits)} (median {raw:g}), not in the unit it is "
            f"read in: give the unit in its header ('{name} [{fits[0]}]') or for all lengths (units='{fits[0]}')"
        )


def _mesh_names(people: People) -> list[str]:
    """A file name per person: the first kept column's value where those are distinct and
    safe as file names, else ``row-N``."""
    n = len(people.values)
    if people.kept.num_columns:
        ids = [str(v) for v in people.kept.column(0).to_pylist()]
        if len(set(ids)) == n and all(re.fullmatch(r"[\w.\-]+", i) and i not in (".", "..") for i in ids):
            return ids
    return [f"row-{i}" for i in range(n)]


def _job(model: SpringModel, people: People, chunk: int, mesh_dir: Path | None, options: dict) -> dict:
    """What a run's parts depend on: the table, the model, the fit's options, the chunk size
    and the meshes."""
    digest = hashlib.sha256(np.ascontiguousarray(people.values).tobytes())
    digest.update(json.dumps([people.names, people.errors, people.kept.column_names]).encode())
    for c in people.kept.columns:
        digest.update(json.dumps([str(v) for v in c.to_pylist()]).encode())
    arrays = {k: np.asarray(getattr(model, k)) for k in ("global_map", "mean_parameters", "pca_std")}
    return {
        "table": digest.hexdigest(),
        "model": content_hash(arrays),
        "chunk": chunk,
        "options": repr(sorted(options.items())),
        "meshes": None if mesh_dir is None else str(mesh_dir),
    }


def _open_parts(parts: Path, job: dict) -> None:
    """The parts folder of ``job``: kept where an earlier run of the same job left it, else
    emptied."""
    record = parts / "job.json"
    try:
        same = json.loads(record.read_text()) == job
    except (OSError, ValueError):
        same = False
    if not same:
        shutil.rmtree(parts, ignore_errors=True)
        parts.mkdir(parents=True)
        atomic_write_bytes(record, json.dumps(job).encode())


def _part_name(lo: int) -> str:
    return f"part-{lo:09d}.parquet"


def _table_bytes(table: "pa.Table", kind: str) -> bytes:
    import pyarrow as pa  # noqa: PLC0415 (optional: the [tables] extra)
    import pyarrow.csv as pcsv  # noqa: PLC0415 (optional: the [tables] extra)
    import pyarrow.parquet as pq  # noqa: PLC0415 (optional: the [tables] extra)

    sink = pa.BufferOutputStream()
    if kind == "parquet":
        pq.write_table(table, sink)
    else:
        pcsv.write_csv(table, sink)
    return sink.getvalue().to_pybytes()


def _assemble(parts: Path, starts: list[int], out: Path) -> None:
    """Write the output from the parts, in row order, through a temporary file and a rename."""
    import pyarrow.csv as pcsv  # noqa: PLC0415 (optional: the [tables] extra)
    import pyarrow.parquet as pq  # noqa: PLC0415 (optional: the [tables] extra)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    writer = None
    try:
        for lo in starts:
            table = pq.read_table(parts / _part_name(lo))
            if writer is None:
                kind = FORMATS[out.suffix.lower()]
                writer = pq.ParquetWriter(tmp, table.schema) if kind == "parquet" else pcsv.CSVWriter(tmp, table.schema)
            writer.write_table(table)
        if writer is None:  # an empty table: its header alone
            raise InputError("the table has no rows")
        writer.close()
        writer = None
        os.replace(tmp, out)
    finally:
        if writer is not None:
            writer.close()
        tmp.unlink(missing_ok=True)
