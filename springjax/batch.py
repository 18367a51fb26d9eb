"""Batches of scans: register every scan of a folder into another, resumably.

:func:`register_many` is the driver around :func:`springjax.register`: it finds the scans,
skips those already done, records each result (or failure) next to its mesh, and reports
progress. Every file it writes is written atomically, the record last, so a run that is
interrupted resumes where it stopped.
"""

import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path

from .meshfiles import write_mesh
from .registration import RegistrationSettings, register
from .store import atomic_write_bytes
from .template import Template

__all__ = ["register_many"]


def register_many(
    template: Template,
    scans: str | os.PathLike | Iterable[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    model=None,
    settings: RegistrationSettings | None = None,
    units: str | None = None,
    suffix: str = ".obj",
    on_progress: Callable[[int, int, str], None] | None = None,
) -> list[Path]:
    """Register every scan (a folder's ``*.ply``/``*.obj``, or a list of files) into ``out_dir``.

    Each scan ``NAME`` gives ``out_dir/NAME{suffix}`` (the mesh) and ``NAME.registration.json``
    (success, message, stats), both written atomically, the JSON last: a scan whose JSON
    exists is skipped, so an interrupted run resumes where it stopped. A scan that fails to
    load or register, for whatever reason (a damaged file or sidecar, bad values), is recorded
    in its JSON (``success: false`` and the error) and the run goes on; an interruption
    (Ctrl-C) stops it.

    Returns the list of mesh paths written or found.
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
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i, path in enumerate(paths):
        mesh_path = out / (path.stem + suffix)
        log_path = out / (path.stem + ".registration.json")
        if log_path.is_file():
            written.append(mesh_path)
            if on_progress:
                on_progress(i + 1, len(paths), f"{path.name}: done before")
            continue
        try:
            res = register(template, path, model=model, settings=settings, units=units)
        except Exception as err:  # a broken scan is recorded, whatever broke, and the run goes on
            record = {"scan": str(path), "success": False, "message": f"{type(err).__name__}: {err}"}
        else:
            write_mesh(mesh_path, res.vertices, template.faces)
            written.append(mesh_path)
            record = {
                "scan": str(path),
                "mesh": str(mesh_path),
                "success": res.success,
                "message": res.message,
                "seconds": res.seconds,
                "mean_residual_m": float(res.residuals.mean()),
                "stats": res.stats,
            }
        atomic_write_bytes(log_path, json.dumps(record, indent=1).encode())
        if on_progress:
            on_progress(i + 1, len(paths), f"{path.name}: {'ok' if record['success'] else record['message']}")
    return written
