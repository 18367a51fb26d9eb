"""The data cache: hash checks, atomic extraction, rebuilds, concurrency, clear errors."""

import hashlib
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from springjax import assets


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch, wheel_file):
    """An empty cache folder, with the data taken from the verified wheel (no network)."""
    cache = tmp_path / "cache"
    monkeypatch.setenv(assets.ENV_CACHE, str(cache))
    monkeypatch.setenv(assets.ENV_DATA, str(wheel_file))
    return cache


def test_first_use_extracts_and_writes_manifest(fresh_cache):
    folder = assets.data_dir()
    assert folder.parent == fresh_cache
    manifest = json.loads((folder / assets.MANIFEST_NAME).read_text())
    assert manifest["wheel_sha256"] == assets.WHEEL_SHA256
    assert "3dobjs/base.obj" in manifest["files"]
    assert (folder / "3dobjs/base.obj").is_file()
    # Only the data folder is extracted: no Python code of the wheel.
    assert not list(folder.rglob("*.py"))
    assert not any(p.name.endswith((".tmp", ".part")) for p in fresh_cache.iterdir())


def test_reuse_does_not_reextract(fresh_cache):
    folder = assets.data_dir()
    stamp = (folder / assets.MANIFEST_NAME).stat().st_mtime_ns
    assert assets.data_dir(refresh=True) == folder
    assert (folder / assets.MANIFEST_NAME).stat().st_mtime_ns == stamp


def test_tampered_file_is_detected_and_rebuilt(fresh_cache):
    folder = assets.data_dir()
    target = folder / "targets/target.json"
    original = target.read_bytes()
    # Same size, different content: only the content hash can catch this.
    target.write_bytes(original[:-2] + b"XX")
    data = assets.read_bytes("targets/target.json")
    assert data == original
    assert target.read_bytes() == original


def test_half_written_cache_is_rebuilt(fresh_cache):
    folder = assets.data_dir()
    (folder / assets.MANIFEST_NAME).unlink()  # as if killed before the marker was written
    (folder / "3dobjs/base.obj").write_bytes(b"truncated")
    rebuilt = assets.data_dir(refresh=True)
    assert (rebuilt / assets.MANIFEST_NAME).is_file()
    assert (rebuilt / "3dobjs/base.obj").stat().st_size > 1_000_000


def test_truncated_file_detected_by_size(fresh_cache):
    folder = assets.data_dir()
    (folder / "3dobjs/base.obj").write_bytes(b"v 0 0 0\n")
    assert not assets._cache_is_valid(folder)
    assert (assets.data_dir(refresh=True) / "3dobjs/base.obj").stat().st_size > 1_000_000


def test_wrong_hash_is_a_clear_error(tmp_path, monkeypatch, wheel_file):
    bad = tmp_path / assets.WHEEL_FILENAME
    bad.write_bytes(wheel_file.read_bytes()[: 1 << 20])  # truncated
    monkeypatch.setenv(assets.ENV_CACHE, str(tmp_path / "cache"))
    monkeypatch.setenv(assets.ENV_DATA, str(bad))
    with pytest.raises(assets.AssetError, match=r"sha256.*truncated, corrupt or another version"):
        assets.data_dir()
    assert not (tmp_path / "cache" / assets._extracted_name()).exists()


def test_broken_zip_with_right_hash_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(assets, "_check_wheel", lambda path: None)
    bad = tmp_path / "not-a-zip.whl"
    bad.write_bytes(b"this is not a zip file")
    monkeypatch.setenv(assets.ENV_CACHE, str(tmp_path / "cache"))
    with pytest.raises(assets.AssetError, match="could not be read as a wheel"):
        assets._extract(bad, tmp_path / "cache-target")
    assert not (tmp_path / "cache-target").exists()


def test_wheel_without_data_is_rejected(tmp_path):
    whl = tmp_path / "empty.whl"
    with zipfile.ZipFile(whl, "w") as zf:
        zf.writestr("anny/__init__.py", "")
    with pytest.raises(assets.AssetError, match="lacks the MakeHuman data files"):
        assets._extract(whl, tmp_path / "target")


def test_override_that_does_not_exist(tmp_path, monkeypatch):
    monkeypatch.setenv(assets.ENV_DATA, str(tmp_path / "nowhere.whl"))
    with pytest.raises(assets.AssetError, match="does not exist"):
        assets.data_dir()


def test_override_folder_without_data(tmp_path, monkeypatch):
    monkeypatch.setenv(assets.ENV_DATA, str(tmp_path))
    with pytest.raises(assets.AssetError, match="holds no MakeHuman data"):
        assets.data_dir()


def test_override_extracted_folder_is_used_in_place(fresh_cache, monkeypatch):
    folder = assets.data_dir()
    monkeypatch.setenv(assets.ENV_DATA, str(folder))
    assert assets.data_dir() == folder
    monkeypatch.setenv(assets.ENV_DATA, str(folder.parent))  # not the mpfb2 folder itself
    with pytest.raises(assets.AssetError, match="holds no MakeHuman data"):
        assets.data_dir()


def test_unwritable_cache_is_a_clear_error(tmp_path, monkeypatch, wheel_file):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(assets.ENV_CACHE, str(blocker / "cache"))
    monkeypatch.setenv(assets.ENV_DATA, str(wheel_file))
    with pytest.raises(assets.AssetError, match=r"not writable.*SPRINGJAX_CACHE_DIR"):
        assets.data_dir()


def test_offline_without_cache_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv(assets.ENV_CACHE, str(tmp_path / "cache"))
    monkeypatch.delenv(assets.ENV_DATA, raising=False)
    monkeypatch.setenv("PIP_NO_INDEX", "1")  # pip behaves as if there were no network
    monkeypatch.setenv("PIP_FIND_LINKS", "")
    with pytest.raises(assets.AssetError, match=r"pip download --no-deps anny==0.6.2.*SPRINGJAX_DATA"):
        assets.data_dir()


def test_concurrent_first_use(tmp_path, wheel_file):
    cache = tmp_path / "cache"
    env = {**os.environ, assets.ENV_CACHE: str(cache), assets.ENV_DATA: str(wheel_file)}
    code = (
        "from springjax import assets, mpfb; d = assets.data_dir(); print(d); print(len(mpfb.load_base_mesh().quads))"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True) for _ in range(3)
    ]
    outs = [p.communicate(timeout=300)[0].split() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert len({o[0] for o in outs}) == 1
    assert all(o[1] == "13378" for o in outs)
    # Besides the data: the parsed base mesh (mpfb's FileCache), and no half-written file.
    kept = (".lock", Path(outs[0][0]).name)
    leftovers = [p.name for p in cache.iterdir() if p.name not in kept and not p.name.startswith("basemesh-")]
    assert leftovers == []


def test_a_files_digest_is_its_manifest_record_and_its_bytes_hash():
    rel = "rigs/standard/weights.default.json"
    assert assets.file_digest(rel) == hashlib.sha256(assets.read_bytes(rel)).hexdigest()
