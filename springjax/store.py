"""Files springjax writes, and caches it keeps: written atomically, versioned, checked on read.

Three pieces, used by the dataset, model, scan and cache files alike:

* :func:`atomic_write_bytes` — a temporary file in the same folder, then a rename: a reader
  never sees a half-written file, and an interrupted write leaves the old one.
* :func:`write_versioned` / :func:`read_versioned` — an uncompressed ``.npz`` whose ``meta``
  member (JSON) names its format and version and holds the sha256 of the whole file (every
  array with its name, dtype and shape, and the rest of the metadata). The read checks all
  three and raises the caller's error type with the command that fixes it.
* :class:`FileCache` — arrays derived from the data (parsed targets, geodesic distances),
  keyed by what they are derived from. A cache that cannot be read is rebuilt; one that
  cannot be written only costs the rebuild next time.
"""

import hashlib
import io
import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import numpy as np

__all__ = [
    "FileCache",
    "atomic_write_bytes",
    "content_hash",
    "npz_bytes",
    "read_npz",
    "read_versioned",
    "sparse_arrays",
    "sparse_matrix",
    "write_versioned",
]

# What numpy raises for a missing, truncated or damaged .npz, or one without a member asked for.
_UNREADABLE = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename.

    A reader never sees a half-written file, and an interrupted write leaves the old file.
    The file gets the mode a plain ``open()`` would give it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        # mkstemp creates 0600 files; give the result the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """The bytes of an uncompressed ``.npz`` holding ``arrays``."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]  # (NumPy's stub reads the names as its flags)
    return buf.getvalue()


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every member of an ``.npz`` file, as NumPy arrays (no pickles).

    Raises:
        OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile: what NumPy raises for a
            missing, truncated or damaged file (and ValueError for a member that is no array).
    """
    # Open the file ourselves: np.load leaks its handle when a damaged zip makes it raise.
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    bad = [k for k, a in arrays.items() if not isinstance(a, np.ndarray)]  # e.g. an empty member
    if bad:
        raise ValueError(f"members {bad} of {path} are not arrays")
    return arrays


def content_hash(arrays: Mapping[str, np.ndarray], meta: Mapping | None = None) -> str:
    """sha256 (hex) of a file's whole content: every array's name, dtype, shape and bytes (in
    name order, C order), then ``meta`` as canonical JSON (sorted keys).

    A renamed, reordered, retyped or edited member, or an edited metadata value, changes it.

    >>> a = {"x": np.arange(3)}
    >>> content_hash(a, {"v": 1}) == content_hash(a, {"v": 2})
    False
    """
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    h.update(json.dumps(meta if meta is not None else {}, sort_keys=True).encode())
    return h.hexdigest()


def write_versioned(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], meta: Mapping, *, hash_key: str) -> Path:
    """Write ``arrays`` and a JSON ``meta`` member as one ``.npz``, atomically.

    ``meta[hash_key]`` is set to :func:`content_hash` of all the arrays and the rest of
    ``meta``, so :func:`read_versioned` can tell a damaged or edited file. ``meta`` should
    carry ``format`` and ``version``.
    """
    meta = {**meta, hash_key: content_hash(arrays, meta)}
    return atomic_write_bytes(path, npz_bytes({"meta": np.array(json.dumps(meta)), **arrays}))


def read_versioned(
    path: str | os.PathLike,
    *,
    format: str,
    version: int,
    error: type[Exception],
    what: str,
    missing: str,
    outdated: str,
    required: Iterable[str] = (),
    verify: bool = True,
    hash_key: str = "sha256",
) -> tuple[dict, dict[str, np.ndarray]]:
    """Read a file written by :func:`write_versioned`: ``(meta, arrays)``, checked.

    Args:
        format, version: what the file must say it is.
        error: the exception type raised on any failure.
        what: the file's kind in messages, e.g. ``"springjax model (damaged?)"``.
        missing: the message for a missing file (``{path}`` is filled in).
        outdated: the message's end for another format or version, e.g. the command that rebuilds it.
        required: metadata keys the caller reads (a file without one is an ``error``, not a
            ``KeyError``).
        verify: check the :func:`content_hash` of the whole file against ``meta[hash_key]``.

    Raises:
        error: the file is missing, unreadable, of another format or version, lacks a
            required metadata key, or its content does not match its hash.
    """
    path = Path(path)
    if not path.is_file():
        raise error(missing.format(path=path))
    try:
        arrays = read_npz(path)
        meta = json.loads(str(arrays.pop("meta")))
    except _UNREADABLE as err:
        raise error(f"{path} is not a readable {what}: {err}") from err
    if not isinstance(meta, dict):
        raise error(f"{path} is not a readable {what}: its metadata is a {type(meta).__name__}, not a mapping")
    if meta.get("format") != format or meta.get("version") != version:
        raise error(
            f"{path} is {meta.get('format')!r} format version {meta.get('version')!r}; this springjax reads "
            f"{format!r} format version {version!r}. {outdated}"
        )
    lacking = [k for k in required if k not in meta]
    if lacking:
        raise error(f"{path} is not a readable {what}: its metadata lacks {lacking}")
    if verify:
        rest = {k: v for k, v in meta.items() if k != hash_key}
        if content_hash(arrays, rest) != meta.get(hash_key):
            raise error(f"{path}: its content does not match its recorded hash (damaged or edited file)")
    return meta, arrays


def sparse_arrays(matrix) -> dict[str, np.ndarray]:
    """A SciPy CSR matrix as the arrays a :class:`FileCache` keeps: data, indices, indptr, shape."""
    return {"data": matrix.data, "indices": matrix.indices, "indptr": matrix.indptr, "shape": np.asarray(matrix.shape)}


def sparse_matrix(arrays: Mapping[str, np.ndarray]):
    """The CSR matrix of :func:`sparse_arrays`' arrays (a ``scipy.sparse.csr_matrix``)."""
    import scipy.sparse as sp  # noqa: PLC0415 (this module stays light: most commands never read one)

    shape = tuple(int(n) for n in arrays["shape"])
    return sp.csr_matrix((arrays["data"], arrays["indices"], arrays["indptr"]), shape=shape)


class FileCache:
    """Arrays derived from springjax's data, kept as ``.npz`` files in a cache folder.

    A file is named by a prefix and a key (a hash of everything the arrays derive from), and
    holds the key again, so a file whose name collides or whose content is damaged is never
    used: it is rebuilt. Writing is atomic; a folder that cannot be written only costs the
    rebuild next time.

    Args:
        folder: a function giving the cache folder (called on use, so that a changed
            ``SPRINGJAX_CACHE_DIR`` takes effect).
        prefix: the files' name prefix, e.g. ``"targets"``.

    Example:
        >>> import tempfile
        >>> cache = FileCache(lambda: Path(tempfile.mkdtemp()), "squares")
        >>> cache.get("k1", lambda: {"x": np.arange(3) ** 2})["x"]
        array([0, 1, 4])
    """

    def __init__(self, folder: Callable[[], Path], prefix: str):
        self.folder = folder
        self.prefix = prefix

    def path(self, key: str) -> Path:
        """The file that holds the arrays of ``key``."""
        return self.folder() / f"{self.prefix}-{key}.npz"

    def get(
        self,
        key: str,
        build: Callable[[], Mapping[str, np.ndarray]],
        *,
        valid: Callable[[dict[str, np.ndarray]], bool] = lambda arrays: True,
    ) -> dict[str, np.ndarray]:
        """The arrays of ``key``: read from the cache when there and ``valid``, else built and kept."""
        path = self.path(key)
        try:
            arrays = read_npz(path)
            if str(arrays.pop("key")) == key and valid(arrays):
                return arrays
        except _UNREADABLE:
            pass  # not there yet, or damaged: built below
        arrays = dict(build())
        try:
            atomic_write_bytes(path, npz_bytes({"key": np.array(key), **arrays}))
        except OSError:
            pass  # an unwritable cache only costs the rebuild next time
        return arrays
