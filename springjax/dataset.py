"""Dataset files: populations of bodies on disk, versioned, atomic, checked, resumable.

Format: one uncompressed ``.npz`` (NumPy's zip of ``.npy`` arrays). Chosen over HDF5 or zarr
because it needs no extra dependency, any NumPy reads it, and float32 vertex arrays barely
compress (so zarr's chunked compression would buy little). Members:

=================  =====================================================================
``meta``           JSON: format name and version, n, seed, sampler settings, springjax
                   version, data wheel sha256, and ``vertices_sha256`` (content hash)
``vertices``       (n, V, 3) float32, metres
``phenotypes``     (n, 11) float32, columns ``phenotype_names``
``edits``          (n, E) float32, columns ``edit_names``
``sex``, ``age_years``, ``indices``   per body
=================  =====================================================================

Builds go chunk by chunk into ``PATH.partial/`` (each chunk written atomically); an
interrupted build started again with the same arguments keeps its finished chunks and
continues. Because body i depends only on (seed, i), the result is identical to an
uninterrupted build. The final file is written to a temporary name and renamed into place.
"""

import dataclasses
import hashlib
import io
import json
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import assets
from .io import atomic_write_bytes
from .population import PHENOTYPE_NAMES, Population, SamplerSettings, sample_population

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "DatasetError", "build_dataset", "load_dataset", "save_dataset"]

FORMAT_NAME = "springjax-dataset"
FORMAT_VERSION = 1


class DatasetError(ValueError):
    """A dataset file is missing, truncated, from another version, or inconsistent."""


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _vertices_hash(v: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(v, dtype=np.float32).tobytes()).hexdigest()


def _settings_dict(settings: SamplerSettings) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(settings)))


def save_dataset(path: str | Path, population: Population, *, settings: SamplerSettings | None = None) -> Path:
    """Write a :class:`~springjax.population.Population` as a dataset file (atomically)."""
    from . import __version__

    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n": len(population),
        "seed": population.seed,
        "settings": _settings_dict(settings) if settings is not None else None,
        "springjax_version": __version__,
        "data_wheel_sha256": assets.WHEEL_SHA256,
        "vertices_sha256": _vertices_hash(population.vertices),
    }
    arrays = {
        "meta": np.array(json.dumps(meta)),
        "vertices": np.asarray(population.vertices, dtype=np.float32),
        "phenotypes": np.asarray(population.phenotypes, dtype=np.float32),
        "edits": np.asarray(population.edits, dtype=np.float32),
        "sex": np.asarray(population.sex),
        "age_years": np.asarray(population.age_years, dtype=np.float32),
        "indices": np.asarray(population.indices, dtype=np.int64),
        "phenotype_names": np.array(PHENOTYPE_NAMES),
        "edit_names": np.array(population.edit_names),
    }
    return atomic_write_bytes(path, _npz_bytes(arrays))


def load_dataset(path: str | Path, *, verify: bool = True) -> tuple[Population, dict]:
    """Read a dataset file; returns ``(population, meta)``.

    Checks the format name and version, the array shapes, and (``verify=True``) the
    vertices' content hash.

    Raises:
        DatasetError: the file is missing, not a dataset, truncated, from another format
            version, or its content does not match its hash.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"no dataset file at {path}; build one with `springjax dataset build --out {path}`")
    try:
        # Open the file ourselves: np.load leaks its handle when a damaged zip makes it raise.
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError) as err:
        raise DatasetError(f"{path} is not a readable springjax dataset (truncated or damaged?): {err}") from err
    if meta.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path} is not a springjax dataset (format {meta.get('format')!r})")
    if meta.get("version") != FORMAT_VERSION:
        raise DatasetError(
            f"{path} has dataset format version {meta.get('version')}, this springjax reads version "
            f"{FORMAT_VERSION}; rebuild it with `springjax dataset build`"
        )
    v = arrays.get("vertices")
    n = meta.get("n")
    if v is None or v.ndim != 3 or v.shape[0] != n or v.shape[2] != 3:
        raise DatasetError(f"{path}: vertices have shape {None if v is None else v.shape}, expected ({n}, V, 3)")
    for name in ("phenotypes", "edits", "sex", "age_years", "indices"):
        if name not in arrays or len(arrays[name]) != n:
            raise DatasetError(f"{path}: member {name!r} is missing or has the wrong length")
    if verify and _vertices_hash(v) != meta.get("vertices_sha256"):
        raise DatasetError(f"{path}: vertex data does not match its recorded hash (damaged file)")
    pop = Population(
        vertices=v,
        phenotypes=arrays["phenotypes"],
        edits=arrays["edits"],
        sex=arrays["sex"],
        age_years=arrays["age_years"],
        edit_names=tuple(str(x) for x in arrays["edit_names"]),
        seed=int(meta["seed"]),
        indices=arrays["indices"],
    )
    return pop, meta


def build_dataset(
    path: str | Path,
    n: int,
    *,
    seed: int = 0,
    settings: SamplerSettings | None = None,
    chunk: int = 250,
    on_progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Sample ``n`` bodies and write them to ``path``, resumably.

    Args:
        path: the output ``.npz``.
        n: number of bodies; seed: the population seed; settings: sampler settings.
        chunk: bodies per resumable chunk.
        on_progress: called as ``on_progress(done, n)`` after each chunk (and once at start).

    Raises:
        DatasetError: ``PATH.partial`` holds a build with other arguments (delete it or
            use the same ones).
    """
    if not isinstance(n, int) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if chunk <= 0:
        raise ValueError(f"chunk must be positive, got {chunk}")
    path = Path(path)
    settings = settings or SamplerSettings()
    partial = path.with_name(path.name + ".partial")
    manifest = {"n": n, "seed": seed, "chunk": chunk, "settings": _settings_dict(settings), "version": FORMAT_VERSION}
    partial.mkdir(parents=True, exist_ok=True)
    mpath = partial / "manifest.json"
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except ValueError:
            old = None
        if old is not None and old != manifest:
            raise DatasetError(
                f"{partial} holds an unfinished build with other arguments ({old}); delete it to start over"
            )
    atomic_write_bytes(mpath, json.dumps(manifest).encode())
    starts = list(range(0, n, chunk))
    parts: list[Population] = []
    done = 0
    if on_progress:
        on_progress(0, n)
    for s in starts:
        m = min(chunk, n - s)
        cfile = partial / f"chunk-{s:07d}.npz"
        pop = None
        if cfile.exists():
            try:
                pop, meta = load_dataset(cfile)
                if meta["n"] != m or int(pop.indices[0]) != s:
                    pop = None
            except DatasetError:
                pop = None  # a damaged chunk is simply rebuilt
        if pop is None:
            pop = sample_population(m, seed=seed, start=s, settings=settings)
            save_dataset(cfile, pop, settings=settings)
        parts.append(pop)
        done += m
        if on_progress:
            on_progress(done, n)
    full = Population(
        vertices=np.concatenate([p.vertices for p in parts]),
        phenotypes=np.concatenate([p.phenotypes for p in parts]),
        edits=np.concatenate([p.edits for p in parts]),
        sex=np.concatenate([p.sex for p in parts]),
        age_years=np.concatenate([p.age_years for p in parts]),
        edit_names=parts[0].edit_names,
        seed=seed,
        indices=np.concatenate([p.indices for p in parts]),
    )
    save_dataset(path, full, settings=settings)
    shutil.rmtree(partial, ignore_errors=True)
    return path
