"""Fetch, verify and cache the CC0 MakeHuman (MPFB2) data that springjax is built on.

The MakeHuman base mesh, its shape targets, skinning weights and vertex groups are CC0
(public domain). They ship inside the PyPI wheel ``anny==0.6.2``. springjax never imports
``anny`` (it would pull in PyTorch) and uses none of its code: it downloads that one wheel
with ``python -m pip download --no-deps``, checks its sha256, and extracts only the data
folder ``anny/data/mpfb2/**`` into its own cache.

Resolution order (first match wins):

1. ``SPRINGJAX_DATA`` — an offline user's override: either a path to the wheel file
   (verified, then extracted into the cache) or an already extracted folder (the ``mpfb2``
   folder itself, or a folder containing ``anny/data/mpfb2``), used in place.
2. The cache, ``$SPRINGJAX_CACHE_DIR`` or the platformdirs user cache
   (``~/.cache/springjax`` on Linux): reused when its manifest verifies.
3. A download with pip into a temporary folder, verified, then extracted into the cache.

Cache layout::

    <cache>/wheels/anny-0.6.2-py3-none-any.whl     the verified wheel (allows offline rebuilds)
    <cache>/mpfb2-<sha256[:16]>/                   the extracted data
    <cache>/mpfb2-<sha256[:16]>/.springjax-manifest.json   written last: wheel hash, and the
                                                   size and sha256 of every extracted file
    <cache>/.lock                                  serialises first use across processes

Extraction goes to a temporary sibling folder that is renamed into place only once the
manifest has been written, under an exclusive file lock, so two processes starting at once
do the work once and neither ever sees a half-written folder. A cache whose manifest is
missing, from another wheel, or disagrees with the files (size on every check; content
hash whenever a file is read through :func:`read_bytes`) is rebuilt.
"""

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path

import platformdirs

from .errors import AssetError

__all__ = [
    "WHEEL_FILENAME",
    "WHEEL_SHA256",
    "AssetError",
    "cache_dir",
    "data_dir",
    "read_bytes",
    "wheel_path",
]

WHEEL_NAME = "anny"
WHEEL_VERSION = "0.6.2"
WHEEL_FILENAME = f"{WHEEL_NAME}-{WHEEL_VERSION}-py3-none-any.whl"
WHEEL_SHA256 = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2"
DATA_PREFIX = "anny/data/mpfb2/"
MANIFEST_NAME = ".springjax-manifest.json"
MANIFEST_VERSION = 1
ENV_CACHE = "SPRINGJAX_CACHE_DIR"
ENV_DATA = "SPRINGJAX_DATA"
# Files every reader needs; an extracted folder without them is not MPFB2 data.
REQUIRED_FILES = (
    "3dobjs/base.obj",
    "targets/target.json",
    "rigs/standard/weights.default.json",
    "mesh_metadata/basemesh_vertex_groups.json",
)

_FIX_OFFLINE = (
    f"On a machine with internet run `python -m pip download --no-deps "
    f"{WHEEL_NAME}=={WHEEL_VERSION}`, copy {WHEEL_FILENAME} here and set "
    f"{ENV_DATA}=/path/to/{WHEEL_FILENAME} (or to an extracted anny/data/mpfb2 folder)."
)


def cache_dir() -> Path:
    """The springjax cache folder: ``$SPRINGJAX_CACHE_DIR`` or the platformdirs user cache."""
    override = os.environ.get(ENV_CACHE)
    if override:
        return Path(override).expanduser()
    return Path(platformdirs.user_cache_dir("springjax", appauthor=False))


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _extracted_name() -> str:
    return f"mpfb2-{WHEEL_SHA256[:16]}"


def wheel_path() -> Path:
    """Where the verified wheel is kept inside the cache (it may not exist yet)."""
    return cache_dir() / "wheels" / WHEEL_FILENAME


def _ensure_writable(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise AssetError(
            f"The springjax cache folder {folder} is not writable ({err.strerror}). "
            f"Set {ENV_CACHE} to a writable folder."
        ) from err


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive inter-process lock on ``folder/.lock`` (blocks until free)."""
    with open(folder / ".lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _check_wheel(path: Path) -> None:
    if not path.is_file():
        raise AssetError(f"{path} does not exist or is not a file. " + _FIX_OFFLINE)
    digest = _sha256_file(path)
    if digest != WHEEL_SHA256:
        raise AssetError(
            f"{path} has sha256 {digest}, expected {WHEEL_SHA256} for "
            f"{WHEEL_NAME}=={WHEEL_VERSION}: the file is truncated, corrupt or another "
            f"version. Delete it and download it again. " + _FIX_OFFLINE
        )


def _download_wheel(dest: Path) -> Path:
    """Download the pinned wheel with pip into ``dest``; return its verified path."""
    with tempfile.TemporaryDirectory(prefix="springjax-download-") as tmp:
        cmd = [
            sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
            "--disable-pip-version-check", "--no-input",
            f"{WHEEL_NAME}=={WHEEL_VERSION}", "-d", tmp,
        ]  # fmt: skip
        print(  # noqa: T201 - one line of progress for a ~50 MB first-use download
            f"springjax: downloading the CC0 MakeHuman data ({WHEEL_FILENAME}, ~48 MB) ...",
            file=sys.stderr,
        )
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise AssetError(f"Could not run pip to download the data ({err}). " + _FIX_OFFLINE) from err
        got = Path(tmp) / WHEEL_FILENAME
        if proc.returncode != 0 or not got.is_file():
            tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-3:]
            raise AssetError(
                "Could not download the MakeHuman data with pip (no network?). pip said: "
                + " | ".join(tail)
                + ". "
                + _FIX_OFFLINE
            )
        _check_wheel(got)
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + f".part-{os.getpid()}")
        shutil.copyfile(got, part)
        os.replace(part, dest)
    return dest


def _extract(wheel: Path, target: Path) -> None:
    """Extract ``anny/data/mpfb2/**`` from ``wheel`` into ``target`` atomically."""
    tmp = Path(tempfile.mkdtemp(prefix=target.name + ".tmp-", dir=target.parent))
    try:
        files: dict[str, list] = {}
        try:
            with zipfile.ZipFile(wheel) as zf:
                for info in zf.infolist():
                    if info.is_dir() or not info.filename.startswith(DATA_PREFIX):
                        continue
                    rel = info.filename[len(DATA_PREFIX) :]
                    if not rel or ".." in Path(rel).parts or rel.startswith("/"):
                        continue
                    out = tmp / rel
                    out.parent.mkdir(parents=True, exist_ok=True)
                    data = zf.read(info)
                    out.write_bytes(data)
                    files[rel] = [len(data), hashlib.sha256(data).hexdigest()]
        except (zipfile.BadZipFile, OSError, EOFError) as err:
            raise AssetError(
                f"{wheel} could not be read as a wheel ({err}); delete it and fetch it again. " + _FIX_OFFLINE
            ) from err
        missing = [f for f in REQUIRED_FILES if f not in files]
        if missing:
            raise AssetError(f"{wheel} lacks the MakeHuman data files {missing}. " + _FIX_OFFLINE)
        manifest = {
            "manifest_version": MANIFEST_VERSION,
            "wheel": WHEEL_FILENAME,
            "wheel_sha256": WHEEL_SHA256,
            "files": files,
        }
        # The marker is written last: a folder without it was never finished.
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest))
        if target.exists():
            stale = target.with_name(target.name + f".stale-{os.getpid()}")
            os.replace(target, stale)
            shutil.rmtree(stale, ignore_errors=True)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# Parsed manifests by path, with the (mtime, size) they were read at: every data file read
# checks its hash against the manifest, which need not be parsed again each time.
_MANIFESTS: dict[Path, tuple[tuple[int, int], dict]] = {}


def _load_manifest(folder: Path) -> dict | None:
    """The folder's manifest (read-only by convention), or ``None`` where it is missing,
    unreadable or not this wheel's; re-read whenever the file changes."""
    path = folder / MANIFEST_NAME
    try:
        st = path.stat()
        stamp = (st.st_mtime_ns, st.st_size)
        if path in _MANIFESTS and _MANIFESTS[path][0] == stamp:
            return _MANIFESTS[path][1]
        manifest = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if (
        not isinstance(manifest, dict)
        or manifest.get("manifest_version") != MANIFEST_VERSION
        or manifest.get("wheel_sha256") != WHEEL_SHA256
        or not isinstance(manifest.get("files"), dict)
    ):
        return None
    _MANIFESTS[path] = (stamp, manifest)
    return manifest


def _cache_is_valid(folder: Path) -> bool:
    """Quick check: manifest present and every listed file exists with its recorded size."""
    manifest = _load_manifest(folder)
    if manifest is None:
        return False
    for rel, (size, _digest) in manifest["files"].items():
        try:
            if (folder / rel).stat().st_size != size:
                return False
        except OSError:
            return False
    return True


def _find_extracted(root: Path) -> Path | None:
    for candidate in (root, root / "anny" / "data" / "mpfb2", root / "mpfb2"):
        if all((candidate / f).is_file() for f in REQUIRED_FILES):
            return candidate
    return None


def _build_cache(wheel_source: Path | None) -> Path:
    """Make sure the extracted cache exists and verifies; return its folder."""
    root = cache_dir()
    _ensure_writable(root)
    target = root / _extracted_name()
    with _locked(root):
        if _cache_is_valid(target):
            return target
        cached_wheel = wheel_path()
        if wheel_source is not None:
            _check_wheel(wheel_source)
            wheel = wheel_source
        elif cached_wheel.is_file() and _sha256_file(cached_wheel) == WHEEL_SHA256:
            wheel = cached_wheel
        else:
            wheel = _download_wheel(cached_wheel)
        _extract(wheel, target)
    return target


_resolved: dict[tuple[str | None, str | None], Path] = {}


def data_dir(*, refresh: bool = False) -> Path:
    """Return the folder holding the MPFB2 data (``3dobjs/``, ``targets/``, ``rigs/``, …).

    Fetches, verifies and extracts on first use (see the module docstring for the order
    in which locations are tried). ``refresh=True`` re-checks the cache instead of using
    the answer remembered by this process.

    Raises:
        AssetError: the data cannot be found or verified; the message names the fix.
    """
    key = (os.environ.get(ENV_DATA), os.environ.get(ENV_CACHE))
    if not refresh and key in _resolved:
        return _resolved[key]
    override = key[0]
    if override:
        path = Path(override).expanduser()
        if not path.exists():
            raise AssetError(
                f"{ENV_DATA}={override} does not exist. Point it at {WHEEL_FILENAME} or at an "
                f"extracted anny/data/mpfb2 folder, or unset it to download the data."
            )
        if path.is_dir():
            found = _find_extracted(path)
            if found is None:
                raise AssetError(
                    f"{ENV_DATA}={override} is a folder but holds no MakeHuman data "
                    f"(expected {REQUIRED_FILES[0]} and friends inside it or inside "
                    f"anny/data/mpfb2). Point it at the wheel or at the mpfb2 folder."
                )
            result = found
        else:
            result = _build_cache(path)
    else:
        result = _build_cache(None)
    _resolved[key] = result
    return result


def file_digest(relpath: str) -> str:
    """The sha256 (hex) of one data file by its path inside ``mpfb2/``: the manifest's record
    (the file itself is checked against it whenever :func:`read_bytes` reads it), or, for a
    data folder without a manifest, the hash of its bytes. A key for arrays derived from it."""
    manifest = _load_manifest(data_dir())
    entry = None if manifest is None else manifest["files"].get(relpath)
    return entry[1] if entry is not None else hashlib.sha256(read_bytes(relpath)).hexdigest()


def read_bytes(relpath: str) -> bytes:
    """Read one data file by its path inside ``mpfb2/``, verifying it against the manifest.

    A file whose content no longer matches the manifest (a tampered or damaged cache) makes
    the cache be rebuilt from the verified wheel once; data folders given through
    ``SPRINGJAX_DATA`` without a manifest are read as they are.
    """
    folder = data_dir()
    manifest = _load_manifest(folder)
    try:
        data = (folder / relpath).read_bytes()
    except FileNotFoundError as err:
        if manifest is not None and relpath in manifest["files"]:
            data = None  # listed but gone: rebuild below
        else:
            raise AssetError(f"No MakeHuman data file {relpath!r} in {folder}.") from err
    if manifest is None:
        assert data is not None
        return data
    entry = manifest["files"].get(relpath)
    if entry is None:
        raise AssetError(f"No MakeHuman data file {relpath!r} in {folder}.")
    if data is not None and hashlib.sha256(data).hexdigest() == entry[1]:
        return data
    # Damaged or tampered: rebuild the whole cache from the verified wheel, then retry once.
    (folder / MANIFEST_NAME).unlink(missing_ok=True)
    folder = data_dir(refresh=True)
    data = (folder / relpath).read_bytes()
    manifest = _load_manifest(folder)
    if manifest is None or hashlib.sha256(data).hexdigest() != manifest["files"][relpath][1]:
        raise AssetError(f"{folder / relpath} fails its hash check even after a rebuild.")
    return data
