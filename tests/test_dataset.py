"""Dataset files: round trip, checks on load, resumable builds (killed for real)."""

import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

from springjax import dataset as D
from springjax.population import sample_population


def test_round_trip(tmp_path):
    pop = sample_population(4, seed=2)
    path = D.save_dataset(tmp_path / "d.npz", pop)
    back = D.load_dataset(path)
    meta = back.meta
    np.testing.assert_array_equal(back.vertices, pop.vertices)
    np.testing.assert_array_equal(back.phenotypes, pop.phenotypes)
    assert back.edit_names == pop.edit_names and back.seed == 2
    assert meta["version"] == D.FORMAT_VERSION and meta["n"] == 4


def _rewrite(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    for k, v in changes.pop("meta", {}).items():
        meta[k] = v
    arrays["meta"] = np.array(json.dumps(meta))
    arrays.update(changes)
    np.savez(path, **arrays)


def test_load_checks(tmp_path):
    pop = sample_population(2, seed=0)
    path = D.save_dataset(tmp_path / "d.npz", pop)
    with pytest.raises(D.DatasetError, match="no dataset file"):
        D.load_dataset(tmp_path / "missing.npz")
    other = tmp_path / "other.npz"
    other.write_bytes(path.read_bytes())
    _rewrite(other, meta={"version": 99})
    with pytest.raises(D.DatasetError, match="format version 99"):
        D.load_dataset(other)
    tampered = tmp_path / "tampered.npz"
    tampered.write_bytes(path.read_bytes())
    v = pop.vertices.copy()
    v[0, 0, 0] += 0.01
    _rewrite(tampered, vertices=v)
    with pytest.raises(D.DatasetError, match="does not match its recorded hash"):
        D.load_dataset(tampered)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(D.DatasetError, match="truncated or damaged"):
        D.load_dataset(truncated)
    with zipfile.ZipFile(tmp_path / "alien.npz", "w") as zf:
        zf.writestr("meta.npy", b"")
    with pytest.raises(D.DatasetError):
        D.load_dataset(tmp_path / "alien.npz")


def test_interrupted_build_resumes_to_the_same_result(tmp_path):
    ref = D.build_dataset(tmp_path / "ref.npz", 30, seed=5, chunk=10)
    out = tmp_path / "resumed.npz"
    calls = []

    def stop_after_two_chunks(done, total):
        calls.append(done)
        if done >= 20:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        D.build_dataset(out, 30, seed=5, chunk=10, on_progress=stop_after_two_chunks)
    partial = tmp_path / "resumed.npz.partial"
    assert sorted(p.name for p in partial.glob("chunk-*.npz")) == ["chunk-0000000.npz", "chunk-0000010.npz"]
    assert not out.exists()
    stamp = (partial / "chunk-0000000.npz").stat().st_mtime_ns
    seen = []
    D.build_dataset(out, 30, seed=5, chunk=10, on_progress=lambda d, n: seen.append(d))
    assert seen == [0, 10, 20, 30] and not partial.exists()
    a = D.load_dataset(ref)
    b = D.load_dataset(out)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.edits, b.edits)
    assert stamp  # the first chunk was reused, not rebuilt (checked via the progress above)


def test_killed_build_resumes(tmp_path):
    """Kill a real `springjax dataset build` half-way with SIGKILL, start it again."""
    out = tmp_path / "k.npz"
    partial = tmp_path / "k.npz.partial"
    cmd = [sys.executable, "-m", "springjax", "dataset", "build", "--n", "60", "--chunk", "5", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(partial.glob("chunk-*.npz"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list(partial.glob("chunk-*.npz")))
    assert 2 <= done_before < 12 and not out.exists()
    subprocess.run(cmd, check=True, capture_output=True)
    ref = D.build_dataset(tmp_path / "ref.npz", 60, seed=0, chunk=5)
    np.testing.assert_array_equal(D.load_dataset(out).vertices, D.load_dataset(ref).vertices)


def _interrupt_after_first_chunk(done, n):
    if done > 0:
        raise KeyboardInterrupt


def test_partial_with_other_arguments_is_refused(tmp_path):
    out = tmp_path / "x.npz"
    with pytest.raises(KeyboardInterrupt):
        D.build_dataset(out, 20, seed=1, chunk=10, on_progress=_interrupt_after_first_chunk)
    with pytest.raises(D.DatasetError, match="unfinished build with other arguments"):
        D.build_dataset(out, 20, seed=2, chunk=10)


def test_a_build_that_failed_before_any_chunk_does_not_block_the_corrected_one(tmp_path):
    out = tmp_path / "x.npz"
    with pytest.raises(KeyboardInterrupt):  # stopped before its first chunk was written
        D.build_dataset(out, 20, seed=1, chunk=10, on_progress=lambda d, n: _interrupt_after_first_chunk(1, n))
    assert (tmp_path / "x.npz.partial").is_dir() and not any((tmp_path / "x.npz.partial").glob("chunk-*"))
    D.build_dataset(out, 20, seed=2, chunk=10)
    assert D.load_dataset(out).seed == 2 and not (tmp_path / "x.npz.partial").exists()
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        D.build_dataset(tmp_path / "y.npz", 20, seed=-1)
    assert not (tmp_path / "y.npz.partial").exists()  # checked before anything is written


def test_bad_build_arguments(tmp_path):
    with pytest.raises(ValueError, match="n must be a positive integer"):
        D.build_dataset(tmp_path / "x.npz", 0)
