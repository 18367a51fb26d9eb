"""Batches of scans: register every scan of a folder into another, resumably.

:func:`register_many` is the driver around :func:`springjax.register`: it finds the scans,
skips those already done, records each result (or failure) next to its mesh, and reports
progress. Every file it writes is written atomically, the record last, so a run that is
interrupted resumes where it stopped.
"""

import json
import os
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .meshfiles import write_mesh
from .registration import RegistrationResult, RegistrationSettings, register
from .store import atomic_write_bytes
from .template import Template

if TYPE_CHECKING:
    from .distributed import RayExecutor

__all__ = ["output_names", "register_many"]


def output_names(paths: Sequence[Path]) -> list[str]:
    """One output name per input scan, distinct even where scans share a stem.

    A scan's name is its stem (``NAME.ply`` → ``NAME``) when no other input has that stem;
    else its file name (``NAME.ply``, ``NAME.obj``); else, where even those repeat (the same
    file name in two folders), the file name and its position among the inputs.

    >>> output_names([Path("a.ply"), Path("b.ply"), Path("b.obj"), Path("x/c.ply"), Path("y/c.ply")])
    ['a', 'b.ply', 'b.obj', 'c.ply-3', 'c.ply-4']
    """
    stems = Counter(p.stem for p in paths)
    names = [p.stem if stems[p.stem] == 1 else p.name for p in paths]
    repeated = Counter(names)
    return [n if repeated[n] == 1 else f"{n}-{i}" for i, n in enumerate(names)]


def register_many(
    template: Template,
    scans: str | os.PathLike | Iterable[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    model=None,
    settings: RegistrationSettings | None = None,
    units: str | None = None,
    suffix: str = ".obj",
    write: str = "posed",
    up=None,
    forward=None,
    retry_failed: bool = False,
    on_progress: Callable[[int, int, str], None] | None = None,
    executor: "RayExecutor | None" = None,
) -> list[Path]:
    """Register every scan (a folder's ``*.ply``/``*.obj``, or a list of files) into ``out_dir``.

    Each scan gives ``out_dir/NAME{suffix}`` (the mesh) and ``NAME.registration.json``
    (success, message, pose, stats), with ``NAME`` from :func:`output_names`, so that every scan
    has its own outputs. ``write`` picks the mesh: ``"posed"`` (the registered body as the scan
    stands), ``"rest"`` (un-posed into the template's pose and frame, for training a shape model
    from scans in different poses) or ``"both"`` (the rest body as ``NAME.rest{suffix}`` beside
    it). ``up`` and ``forward`` are passed to :func:`~springjax.register` for every scan.
    Both are written atomically, the JSON last: a scan whose JSON and mesh
    exist is skipped, so an interrupted run resumes where it stopped. A scan that fails to load
    or register, for whatever reason (a damaged file or sidecar, bad values), is recorded in
    its JSON (``success: false`` and the error) and the run goes on; an interruption (Ctrl-C)
    stops it. A rerun tries a recorded failure again only with ``retry_failed=True``.

    With ``executor`` (a started :class:`springjax.distributed.RayExecutor`) the scans are
    registered on its workers, each of which compiles once and then takes scans; this process
    still decides what is left to do and writes every result as it arrives, so the guarantees
    above hold unchanged, and a scan whose worker died under it (more often than the executor
    retries) is recorded as a failure. ``on_progress(done, total, message)`` is called once
    per scan, in the order they finish.

    Returns:
        The mesh paths of this run and of earlier ones, one per scan that has a mesh (a scan
        that failed to load or register has none).
    """
    if isinstance(scans, str | os.PathLike):
        folder = Path(scans)
        if not folder.is_dir():
            raise ValueError(f"{folder} is not a folder of scans")
        paths = sorted(
            p for p in folder.iterdir() if p.suffix.lower() in (".ply", ".obj") and not p.name.endswith(".truth.npz")
        )
    else:
        paths = [Path(p) for p in scans]
    if not paths:
        raise ValueError("no scans to register")
    if write not in ("posed", "rest", "both"):
        raise ValueError(f"write must be 'posed', 'rest' or 'both', got {write!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    todo: list[tuple[Path, str]] = []  # (scan, output name) still to register
    done = 0
    for path, name in zip(paths, output_names(paths), strict=True):
        mesh_path = out / (name + suffix)
        before = _earlier_record(out / (name + ".registration.json"))
        lost = before is not None and "mesh" in before and not mesh_path.is_file()  # its mesh is gone
        retry = before is not None and retry_failed and not before["success"]
        if before is None or lost or retry:
            todo.append((path, name))
            continue
        if mesh_path.is_file():
            written.append(mesh_path)
        done += 1
        if on_progress:
            status = "done before" if before["success"] else f"failed before: {before['message']}"
            on_progress(done, len(paths), f"{path.name}: {status}")
    shared = (template, model, settings, units, up, forward)
    if executor is None:
        outcomes: Iterable[tuple[int, bool, Any]] = (
            (k, *_run_here(shared, str(path))) for k, (path, _) in enumerate(todo)
        )
    else:
        outcomes = executor.map(_register_task, [str(path) for path, _ in todo], shared)
    for k, ok, value in outcomes:
        path, name = todo[k]
        mesh, record = _write_outcome(out, path, name, suffix, write, template.faces, ok, value)
        if mesh is not None:
            written.append(mesh)
        done += 1
        if on_progress:
            on_progress(done, len(paths), f"{path.name}: {'ok' if record['success'] else record['message']}")
    return written


def _register_task(shared: tuple, path: str) -> RegistrationResult:
    """One scan's registration, where it runs (here, or on an executor's worker)."""
    template, model, settings, units, up, forward = shared
    return register(template, path, model=model, settings=settings, units=units, up=up, forward=forward)


def _run_here(shared: tuple, path: str) -> tuple[bool, Any]:
    """:func:`_register_task` in this process, a failure of any kind as its message (as an
    executor's worker reports it)."""
    try:
        return True, _register_task(shared, path)
    except Exception as err:  # a broken scan is recorded, whatever broke, and the run goes on
        return False, f"{type(err).__name__}: {err}"


def _write_outcome(
    out: Path, path: Path, name: str, suffix: str, write: str, faces: np.ndarray, ok: bool, value: Any
) -> tuple[Path | None, dict]:
    """Write one scan's outcome: its mesh(es), then its record (JSON), each atomically.

    Returns:
        The main mesh's path (``None`` for a failure) and the record.
    """
    mesh_path = out / (name + suffix)
    if not ok:
        mesh_path.unlink(missing_ok=True)  # no mesh of an earlier try stands for this failure
        record = {"scan": str(path), "success": False, "message": value}
        mesh = None
    else:
        res: RegistrationResult = value
        rest_path = out / (name + ".rest" + suffix)
        if write == "both":
            write_mesh(rest_path, res.rest_vertices, faces)
        # the main mesh last: its presence (with the JSON) marks the scan done
        write_mesh(mesh_path, res.rest_vertices if write == "rest" else res.vertices, faces)
        mesh = mesh_path
        record = {
            "scan": str(path),
            "mesh": str(mesh_path),
            "written": write,
            "success": res.success,
            "message": res.message,
            "seconds": res.seconds,
            "mean_residual_m": float(res.residuals.mean()),
            "pose": res.pose.tolist(),
            "stats": res.stats,
        }
        if write == "both":
            record["rest_mesh"] = str(rest_path)
    atomic_write_bytes(out / (name + ".registration.json"), json.dumps(record, indent=1).encode())
    return mesh, record


def _earlier_record(log_path: Path) -> dict | None:
    """The record an earlier run left for a scan, or ``None`` where there is none or it cannot
    be read (then the scan is registered again)."""
    try:
        record = json.loads(log_path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("success"), bool):
        return None
    return record
