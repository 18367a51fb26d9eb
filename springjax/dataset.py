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

**Chunked datasets**, for more bodies than memory holds (30,000 bodies are 4.8 GB of
vertices): a folder (any path not ending in ``.npz``) of the same chunk files, each a dataset
file of its own (versioned, hashed, checked when read), and ``dataset.json``, written last,
listing them. :func:`load_dataset` gives a :class:`ChunkedDataset`, which reads one chunk
at a time; :meth:`springjax.SpringModel.train` streams it. Chosen over zarr: each chunk keeps
the single-file format's checks (a damaged chunk is found, not read as bodies), the build's
resumability is the single file's, and nothing is added to the dependencies.
"""

import dataclasses
import json
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from . import assets
from ._version import __version__
from .errors import DatasetError
from .population import PHENOTYPE_NAMES, Population, SamplerSettings, population_fields, sample_population
from .store import atomic_write_bytes, read_versioned, write_versioned

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "ChunkedDataset",
    "Dataset",
    "DatasetError",
    "build_dataset",
    "load_dataset",
    "save_dataset",
]

FORMAT_NAME = "springjax-dataset"
FORMAT_VERSION = 3  # 2: the hash covers the whole file; 3: the calibrated sampler, `resampled`


def _settings_dict(settings: SamplerSettings) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(settings)))


def save_dataset(path: str | Path, population: Population, *, settings: SamplerSettings | None = None) -> Path:
    """Write a :class:`~springjax.population.Population` as a dataset file (atomically)."""
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n": len(population),
        "seed": population.seed,
        "settings": _settings_dict(settings) if settings is not None else None,
        "springjax_version": __version__,
        "data_wheel_sha256": assets.WHEEL_SHA256,
    }
    arrays = {
        "vertices": np.asarray(population.vertices, dtype=np.float32),
        "phenotypes": np.asarray(population.phenotypes, dtype=np.float32),
        "edits": np.asarray(population.edits, dtype=np.float32),
        "sex": np.asarray(population.sex),
        "age_years": np.asarray(population.age_years, dtype=np.float32),
        "indices": np.asarray(population.indices, dtype=np.int64),
        "resampled": np.asarray(population.resampled, dtype=np.int64),
        "phenotype_names": np.array(PHENOTYPE_NAMES),
        "edit_names": np.array(population.edit_names),
    }
    return write_versioned(path, arrays, meta, hash_key="sha256")


@dataclasses.dataclass(frozen=True)
class Dataset(Population):
    """A :class:`~springjax.Population` read from a dataset file, with the file's provenance.

    It is a Population: pass it wherever one is taken (``SpringModel.train(dataset)``).

    Attributes:
        meta: the file's metadata: format and version, n, seed, sampler settings, the
            springjax version and data wheel hash it was built with, its content hash.
    """

    meta: dict


CHUNKED_NAME = "springjax-chunked-dataset"
CHUNKED_INDEX = "dataset.json"


@dataclasses.dataclass(frozen=True)
class ChunkedDataset:
    """A chunked dataset folder (see the module docstring): its bodies are read one chunk at a
    time, so a dataset larger than memory can be trained on.

    Attributes:
        path: the folder.
        meta: ``dataset.json``: format and version, n, seed, chunk size, sampler settings, the
            springjax version and the chunk files with their sizes.
        files: the chunk files, in body order.
        sizes: the bodies in each.
    """

    path: Path
    meta: dict
    files: tuple[Path, ...]
    sizes: tuple[int, ...]

    @property
    def n(self) -> int:
        """The number of bodies."""
        return int(sum(self.sizes))

    def chunks(self, *, verify: bool = True) -> Iterator[Dataset]:
        """Each chunk as a :class:`Dataset`, in body order, read (and checked) when reached."""
        for f, m in zip(self.files, self.sizes, strict=True):
            chunk = _load_file(f, verify=verify)
            if len(chunk.vertices) != m:
                raise DatasetError(f"{f}: holds {len(chunk.vertices)} bodies, {self.path} lists {m}")
            yield chunk

    def load(self) -> Dataset:
        """The whole dataset in memory, as one :class:`Dataset`."""
        parts = list(self.chunks())
        return Dataset(**population_fields(parts, int(self.meta["seed"])), meta=self.meta)


def load_dataset(path: str | Path, *, verify: bool = True) -> "Dataset | ChunkedDataset":
    """Read a dataset file as a :class:`Dataset` (the population and its metadata), or a
    chunked dataset folder as a :class:`ChunkedDataset` (its chunks read when used).

    Checks the format name and version, the array shapes, and (``verify=True``) the
    whole file's content hash (every member with its name, and the metadata); a chunked
    dataset's chunks are checked so as each is read.

    Raises:
        DatasetError: the file is missing, not a dataset, truncated, from another format
            version, or its content does not match its hash; a folder without a finished
            build's ``dataset.json`` or missing a chunk.
    """
    if Path(path).is_dir():
        return _load_chunked(Path(path))
    return _load_file(path, verify=verify)


def _load_file(path: str | Path, *, verify: bool = True) -> Dataset:
    """A single-file dataset (:func:`load_dataset`)."""
    meta, arrays = read_versioned(
        path,
        format=FORMAT_NAME,
        version=FORMAT_VERSION,
        error=DatasetError,
        what="springjax dataset (truncated or damaged?)",
        missing="no dataset file at {path}; build one with `springjax dataset build --out {path}`",
        outdated="Rebuild it with `springjax dataset build`.",
        required=("n", "seed"),
        verify=verify,
    )
    v = arrays.get("vertices")
    n = meta.get("n")
    if v is None or v.ndim != 3 or v.shape[0] != n or v.shape[2] != 3:
        raise DatasetError(f"{path}: vertices have shape {None if v is None else v.shape}, expected ({n}, V, 3)")
    for name in ("phenotypes", "edits", "sex", "age_years", "indices", "resampled"):
        if name not in arrays or len(arrays[name]) != n:
            raise DatasetError(f"{path}: member {name!r} is missing or has the wrong length")
    return Dataset(
        vertices=v,
        phenotypes=arrays["phenotypes"],
        edits=arrays["edits"],
        sex=arrays["sex"],
        age_years=arrays["age_years"],
        edit_names=tuple(str(x) for x in arrays["edit_names"]),
        seed=int(meta["seed"]),
        indices=arrays["indices"],
        resampled=arrays["resampled"],
        meta=meta,
    )


def _load_chunked(folder: Path) -> ChunkedDataset:
    index = folder / CHUNKED_INDEX
    try:
        meta = json.loads(index.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(
            f"{folder} is not a finished chunked dataset (no readable {CHUNKED_INDEX}); an interrupted "
            f"`springjax dataset build --out {folder}` continues where it stopped when run again"
        ) from err
    if not isinstance(meta, dict) or meta.get("format") != CHUNKED_NAME:
        raise DatasetError(f"{index} is not a {CHUNKED_NAME} index")
    if meta.get("version") != FORMAT_VERSION:
        raise DatasetError(
            f"{folder} has version {meta.get('version')!r}, this springjax reads version {FORMAT_VERSION}. "
            "Rebuild it with `springjax dataset build`."
        )
    files = tuple(folder / c["file"] for c in meta["chunks"])
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise DatasetError(f"{folder} lacks chunks {missing[:5]}")
    return ChunkedDataset(folder, meta, files, tuple(int(c["n"]) for c in meta["chunks"]))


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
        path: the output ``.npz``, or a folder (any other path) for a chunked dataset, whose
            bodies are never all in memory at once (see the module docstring).
        n: number of bodies; seed: the population seed; settings: sampler settings.
        chunk: bodies per resumable chunk.
        on_progress: called as ``on_progress(done, n)`` after each chunk (and once at start).

    Raises:
        DatasetError: ``PATH.partial`` holds finished chunks of a build with other arguments
            (delete it or use the same ones). An unfinished build with no finished chunk is
            replaced, so a command that failed early does not block the corrected one.
    """
    if not isinstance(n, int) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if chunk <= 0:
        raise ValueError(f"chunk must be positive, got {chunk}")
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    path = Path(path)
    settings = settings or SamplerSettings()
    chunked = path.suffix.lower() != ".npz"
    partial = path if chunked else path.with_name(path.name + ".partial")
    manifest = {"n": n, "seed": seed, "chunk": chunk, "settings": _settings_dict(settings), "version": FORMAT_VERSION}
    mpath = partial / "manifest.json"
    if chunked and partial.is_dir() and not mpath.exists() and any(partial.iterdir()):
        raise DatasetError(f"{partial} is a folder with other files in it: give a new or empty folder")
    partial.mkdir(parents=True, exist_ok=True)
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except ValueError:
            old = None
        finished = any(partial.glob("chunk-*.npz"))
        if chunked and old == manifest and (partial / CHUNKED_INDEX).is_file():
            if on_progress:
                on_progress(n, n)
            return path  # built before
        if old is not None and old != manifest and finished:  # a build with nothing finished is simply replaced
            raise DatasetError(
                f"{partial} holds {'a' if chunked else 'an unfinished'} build with other arguments ({old}); "
                "delete it to start over"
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
        pop: Population | None = None
        if cfile.exists():
            try:
                pop = _load_file(cfile)
                if pop.meta["n"] != m or int(pop.indices[0]) != s:
                    pop = None
            except DatasetError:
                pop = None  # a damaged chunk is simply rebuilt
        if pop is None:
            pop = sample_population(m, seed=seed, start=s, settings=settings)
            save_dataset(cfile, pop, settings=settings)
        if not chunked:  # a chunked build keeps no bodies in memory
            parts.append(pop)
        done += m
        if on_progress:
            on_progress(done, n)
    if chunked:
        index = {
            "format": CHUNKED_NAME,
            **manifest,
            "springjax_version": __version__,
            "data_wheel_sha256": assets.WHEEL_SHA256,
            "chunks": [{"file": f"chunk-{s:07d}.npz", "n": min(chunk, n - s)} for s in starts],
        }
        atomic_write_bytes(partial / CHUNKED_INDEX, json.dumps(index, indent=1).encode())  # last: the build is done
        return path
    full = Population(**population_fields(parts, seed))
    save_dataset(path, full, settings=settings)
    shutil.rmtree(partial, ignore_errors=True)
    return path
