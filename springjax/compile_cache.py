"""XLA's compiled programs kept between processes, in the springjax cache (``jax/``).

A first fit traces and compiles its solve and the predictions of the unstated measurements;
a first measure compiles its sections. JAX's persistent compilation cache keeps the compiled
programs on disk, so a later process that builds the same program loads it instead of
compiling it again. springjax turns that cache on for the default model and the command
line, in its own cache folder, unless the user chose a folder already
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``'s ``jax_compilation_cache_dir``) or turned
it off with ``SPRINGJAX_COMPILE_CACHE=0``.
"""

import os
from pathlib import Path

import jax

from . import assets

__all__ = ["ENV_SWITCH", "MAX_BYTES", "prune", "use_compile_cache"]

ENV_SWITCH = "SPRINGJAX_COMPILE_CACHE"
"""Set to ``0`` to keep springjax from turning JAX's persistent compilation cache on."""

MAX_BYTES = 1 << 30
"""The cache is trimmed to this size (1 GiB) when springjax turns it on, oldest first."""


def use_compile_cache() -> Path | None:
    """Turn JAX's persistent compilation cache on in ``cache_dir()/jax``, trimmed to
    :data:`MAX_BYTES`, unless a folder is set already or :data:`ENV_SWITCH` is ``0``.

    Returns:
        The folder in use (the user's own where one is set), or ``None`` when it is off.
    """
    if os.environ.get(ENV_SWITCH, "1").strip() == "0":
        return None
    current = getattr(jax.config, "jax_compilation_cache_dir", None)
    if current:
        return Path(current)
    folder = assets.cache_dir() / "jax"
    prune(folder, MAX_BYTES)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder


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
