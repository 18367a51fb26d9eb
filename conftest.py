"""Set-up shared by the tests and the doctests: the real data, and never the user's cache.

The MakeHuman data is resolved once, as a user's first run would (from ``SPRINGJAX_DATA`` or the
user cache, downloading and verifying it if needed). Then every test, and every process a test
starts, reads that verified data through ``SPRINGJAX_DATA`` and writes into a cache folder of
its own (``SPRINGJAX_CACHE_DIR``): no test sees what another wrote to its cache, and none
touches the user's (the CLI trims its compile cache there, for one). The caches derived from
the data alone (the parsed targets, the template's geodesics, a default model of a given size)
are built once per run and hard-linked into each test's folder.

XLA's compiled programs depend on the code alone, so the run shares one persistent compile
cache (``JAX_COMPILATION_CACHE_DIR``, also seen by the processes tests start: the CLI, the
notebooks' kernels, and by both worker processes of ``pytest -n 2``), as a user's second run
shares the first's; it starts empty, so every program is still compiled once.
"""

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

# The suite compiles a few hundred XLA programs and runs most of them a few times, so compiling
# is much of its time. Two code-generation settings trade run time for compile time: LLVM's
# optimisation of the machine code (level 0 skips it), and XLA:CPU's MLIR fusion emitters (off:
# its older elemental emitters write each fusion's loops, compiling faster and running slower).
# The README's "Tests and benchmarks" says by how much. Neither changes XLA's semantics (no fast
# math either way), so the tests check the same results; users and benchmarks/ compile at XLA's
# defaults. Set before jax starts its backend (and inherited by the processes tests start); a
# flag XLA_FLAGS already names is left alone.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ['XLA_FLAGS']} --xla_cpu_use_fusion_emitters=false"

import jax
import pytest

from springjax import assets

# Cache files that depend on the data (and this code) only, not on what a test does.
_SHARED = ("targets-*.npz", "geodesics-*.npz", "model-default-*.npz")


@pytest.fixture(scope="session")
def data_files(tmp_path_factory) -> dict[str, Path | None]:
    """``{"data": the verified data folder, "wheel": the verified wheel or None, "shared": the
    run's folder of shared derived caches}``."""
    override = os.environ.get(assets.ENV_DATA)
    data = assets.data_dir()
    wheel = Path(override) if override and Path(override).is_file() else assets.wheel_path()
    return {"data": data, "wheel": wheel if wheel.is_file() else None, "shared": tmp_path_factory.mktemp("shared")}


@pytest.fixture(scope="session")
def compile_cache(tmp_path_factory) -> Path:
    """The run's persistent XLA compile cache (empty at the start of the run), one folder for
    every worker process of a ``pytest -n`` run: a program one worker compiled, the other loads
    (both train the small model and measure bodies, for one). JAX hashes the folder's path into
    its keys (``jax_persistent_cache_enable_xla_caches``), so it must be one folder, not a copy.
    A worker may read a program the other is still writing: JAX then warns that the entry could
    not be read and compiles it (pyproject.toml lets that warning through). JAX's locking, which
    a size limit turns on, would prevent that but rescans the whole folder at every write (the
    README's "Tests and benchmarks" says what that cost)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.getbasetemp().parent / "jax-compile-cache"  # the workers' common folder
        folder.mkdir(exist_ok=True)
    else:
        folder = tmp_path_factory.mktemp("jax-compile-cache")
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Every program, as springjax.compile_cache.use_compile_cache keeps them for a user (a
    # folder set by the environment is used as it is, so the processes tests start get this
    # setting from JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS, set in own_cache).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder


def _link(src: Path, dst: Path) -> None:
    for pattern in _SHARED:
        for f in src.glob(pattern):
            if not (dst / f.name).exists():
                try:
                    os.link(f, dst / f.name)
                except OSError:  # another file system
                    shutil.copy2(f, dst / f.name)


@pytest.fixture(autouse=True)
def own_cache(data_files, compile_cache, tmp_path_factory, monkeypatch) -> Iterator[Path]:
    """This test's own cache folder, set as ``SPRINGJAX_CACHE_DIR``, with the data at ``SPRINGJAX_DATA``."""
    cache = tmp_path_factory.mktemp("cache")
    _link(data_files["shared"], cache)
    monkeypatch.setenv(assets.ENV_DATA, str(data_files["data"]))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(compile_cache))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    monkeypatch.setenv(assets.ENV_CACHE, str(cache))
    yield cache
    _link(cache, data_files["shared"])
