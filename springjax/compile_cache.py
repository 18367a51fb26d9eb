"""XLA's compiled programs kept between processes, in the springjax cache (``jax/``).

A first fit traces and compiles its solve and the predictions of the unstated measurements;
a first measure compiles its sections. JAX's persistent compilation cache keeps the compiled
programs on disk, so a later process that builds the same program loads it instead of
compiling it again. springjax turns that cache on for the default model and the command
line, in its own cache folder, unless the user chose a folder already
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``'s ``jax_compilation_cache_dir``) or turned
it off with ``SPRINGJAX_COMPILE_CACHE=0``.

A compiled program is found in that cache by the hash of the program, so a process must first
trace and lower the program to look it up, and for a fit that is most of the time it takes.
:func:`exported` skips that as well: it keeps the lowered program itself
(:func:`jax.export.export`, serialized) in :func:`program_dir`, under a key that names
everything it was built from; a later process deserializes it and compiles it, which is a hit
in the compilation cache. ``SPRINGJAX_COMPILE_CACHE=0`` turns this store off too.
"""

import functools
import hashlib
import importlib.util
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jaxlib
import numpy as np
from jax import export

from . import _version, assets
from .store import atomic_write_bytes, content_hash

__all__ = [
    "ENV_SWITCH",
    "MAX_BYTES",
    "code_key",
    "codec",
    "enabled",
    "exported",
    "is_stored",
    "program_dir",
    "prune",
    "template_digest",
    "use_compile_cache",
]

ENV_SWITCH = "SPRINGJAX_COMPILE_CACHE"
"""Set to ``0`` to keep springjax from turning JAX's persistent compilation cache on."""

MAX_BYTES = 1 << 30
"""The cache is trimmed to this size (1 GiB) when springjax turns it on, oldest first."""


def use_compile_cache() -> Path | None:
    """Turn JAX's persistent compilation cache on in ``cache_dir()/jax`` (``jax-zstd`` where
    JAX compresses with zstd, :func:`codec`), trimmed to :data:`MAX_BYTES`, for programs of
    any compile time, unless a folder is set already or :data:`ENV_SWITCH` is ``0``.

    Returns:
        The folder in use (the user's own where one is set), or ``None`` when it is off.
    """
    if not enabled():
        return None
    current = getattr(jax.config, "jax_compilation_cache_dir", None)
    if current:
        return Path(current)
    name = codec()
    folder = assets.cache_dir() / ("jax" if name == "zlib" else f"jax-{name}")
    prune(folder, MAX_BYTES)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Keep every program, not only those that took a second to compile: a command's dozens of
    # small ones (each eager operation is one) otherwise compile anew in every process, and
    # loading one is quicker than compiling it.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder


def codec() -> str:
    """The compression JAX's compilation cache writes with: ``"zstd"`` where a zstd module is
    importable (``compression.zstd``, Python ≥ 3.14, or ``zstandard``), else ``"zlib"``.

    JAX picks it at import and reads every entry with it, so an entry written by an
    environment without zstandard is unreadable (a warning, then a recompile) in one that has
    it, which installing an extra such as ``springjax[app]`` brings. The cache folder is named
    by the codec, so the two never read each other's entries.
    """
    for name in ("compression.zstd", "zstandard"):
        try:
            if importlib.util.find_spec(name) is not None:
                return "zstd"
        except ModuleNotFoundError:  # no "compression" package before Python 3.14
            continue
    return "zlib"


def prune(folder: Path, max_bytes: int) -> list[Path]:
    """Delete the least recently used files of ``folder`` until the rest fit in ``max_bytes``.

    Every new jax release, model format or batch size adds programs to the cache and none is
    ever replaced, so without this it only grows. "Used" is the later of a file's access and
    modification times. A program deleted while another process reads it stays readable to
    that process (POSIX); a later run just compiles it again. Returns the deleted paths.

    >>> prune(Path("/nonexistent"), 1 << 30)
    []
    """
    try:
        entries = [(p, p.stat()) for p in folder.iterdir() if p.is_file()]
    except OSError:  # no cache yet, or unreadable: nothing to trim
        return []
    entries.sort(key=lambda e: max(e[1].st_atime, e[1].st_mtime), reverse=True)
    kept, deleted = 0, []
    for path, st in entries:
        kept += st.st_size
        if kept > max_bytes:
            path.unlink(missing_ok=True)
            deleted.append(path)
    return deleted


def enabled() -> bool:
    """Whether springjax keeps programs between processes (:data:`ENV_SWITCH` is not ``0``)."""
    return os.environ.get(ENV_SWITCH, "1").strip() != "0"


def program_dir() -> Path:
    """The folder of the exported programs and their data: ``springjax-programs`` inside the
    compilation cache's folder, where one is in use (clearing that cache clears both), else
    ``cache_dir()/programs``."""
    current = getattr(jax.config, "jax_compilation_cache_dir", None)
    return Path(current) / "springjax-programs" if current else assets.cache_dir() / "programs"


@functools.cache
def code_key() -> str:
    """A hash of what an exported program's meaning depends on besides its inputs: springjax's
    own source (a changed measurement must not load the old program), the jax and jaxlib
    versions, the backend and ``XLA_FLAGS``."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    setup = (_version.__version__, jax.__version__, jaxlib.__version__, jax.default_backend())
    h.update(repr((*setup, os.environ.get("XLA_FLAGS", ""))).encode())
    return h.hexdigest()[:16]


@functools.cache
def template_digest(template) -> str:
    """sha256 (hex) of what a program traced from a :class:`~springjax.template.Template`
    can depend on: its vertices, faces, parts, floor vertices, regions and landmarks, and
    :func:`code_key`. Part of the store key of every program built from a template."""
    t = template
    arrays = {
        "vertices": t.vertices,
        "faces": t.faces,
        "parts": t.vertex_parts,
        "floor": np.asarray(t.floor_vertices),
        **{f"region/{k}": np.asarray(v) for k, v in t.regions.items()},
    }
    return content_hash(arrays, {"landmarks": t.landmarks, "code": code_key()})


# The lapack kernels that jax.export does not yet list as stable; the program is only ever
# loaded by the jax and jaxlib that wrote it (code_key), so their stability does not matter.
_UNLISTED = [export.DisabledSafetyCheck.custom_call(f"lapack_{t}ormqr_ffi") for t in "sd"]


def _program_path(key: str) -> Path:
    return program_dir() / f"{key}.jaxexport"


def is_stored(key: str) -> bool:
    """Whether :func:`exported` would load the program ``key`` rather than export it (the
    store is on and holds a file for it; a damaged one is still exported again)."""
    return enabled() and _program_path(key).is_file()


def exported(key: str | None, build: Callable[[], Callable], *args) -> Any:
    """``jax.jit(build())`` for arguments shaped like ``args``, through the program store.

    With ``key`` (which must name everything ``build()`` depends on, :func:`code_key`
    included), the lowered program is read from ``program_dir()/KEY.jaxexport``, or exported
    there first; the returned function compiles it on its first call (a hit in the
    compilation cache when a process compiled it before). With ``key=None``, or the store
    turned off, it is ``jax.jit(build())``. A damaged or unreadable file is exported again.
    """
    if key is None or not enabled():
        return jax.jit(build())
    path = _program_path(key)
    try:
        program = export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # absent, truncated or from another format: export it anew
        specs = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), args)
        program = export.export(jax.jit(build()), disabled_checks=_UNLISTED)(*specs)
        try:
            prune(path.parent, MAX_BYTES)
            atomic_write_bytes(path, bytes(program.serialize()))
        except OSError:  # a read-only cache: this process still has the program
            pass
    return jax.jit(program.call)
