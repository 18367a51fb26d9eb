"""The program store: a stored program is loaded, not traced again, and a damaged one is rebuilt."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src import compilation_cache as jax_cache

from springjax import compile_cache


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The program folder in use (inside JAX's compilation cache folder where one is set)."""
    monkeypatch.setenv("SPRINGJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(compile_cache.ENV_SWITCH, "1")
    return compile_cache.program_dir()


def test_a_stored_program_is_loaded_without_building_it(store):
    built = []

    def build():
        built.append(1)
        return lambda x, y: (jnp.linalg.qr(x, mode="r"), x @ y)

    x, y = np.arange(12.0).reshape(4, 3) + np.eye(4, 3), np.ones(3)
    first = compile_cache.exported(f"k1-{id(store)}", build, x, y)
    assert built == [1] and (store / f"k1-{id(store)}.jaxexport").is_file()
    again = compile_cache.exported(f"k1-{id(store)}", build, x, y)
    assert built == [1]  # read from the store: not traced again
    for a, b in zip(first(x, y), again(x, y), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(np.asarray(again(x, y)[1]), x @ y)


def test_a_damaged_program_is_exported_again_and_the_switch_turns_the_store_off(store, monkeypatch):
    store.mkdir(parents=True, exist_ok=True)
    (store / f"k2-{id(store)}.jaxexport").write_bytes(b"not a program")
    fn = compile_cache.exported(f"k2-{id(store)}", lambda: lambda x: 2 * x, np.ones(3))
    np.testing.assert_allclose(np.asarray(fn(np.ones(3))), 2.0)
    assert (store / f"k2-{id(store)}.jaxexport").read_bytes() != b"not a program"
    monkeypatch.setenv(compile_cache.ENV_SWITCH, "0")
    compile_cache.exported(f"k3-{id(store)}", lambda: lambda x: x + 1, np.ones(3))
    assert not (store / f"k3-{id(store)}.jaxexport").exists()


def test_the_cache_folder_is_named_by_the_codec_jax_writes_with(tmp_path, monkeypatch):
    # JAX compresses with zstd where a zstd module imports, else zlib, and reads every entry
    # with that one: an environment that gains zstandard (viser brings it) must not read the
    # zlib entries of the folder it used before.
    assert compile_cache.codec() == ("zstd" if (jax_cache.zstd or jax_cache.zstandard) else "zlib")
    monkeypatch.setenv("SPRINGJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(compile_cache.ENV_SWITCH, "1")
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        folder = compile_cache.use_compile_cache()
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    assert folder == tmp_path / ("jax" if compile_cache.codec() == "zlib" else "jax-zstd")
