"""Chunked datasets and the training that streams them: the same model as in memory."""

import shutil

import numpy as np
import pytest

import springjax as sj
from springjax.dataset import ChunkedDataset, DatasetError, build_dataset, load_dataset
from springjax.mapping import randomized_pca, randomized_pca_blocks


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    folder = tmp_path_factory.mktemp("chunked") / "bodies"
    build_dataset(folder, 30, seed=5, chunk=12)
    return load_dataset(folder)


def test_a_chunked_build_is_read_a_chunk_at_a_time_and_resumes(chunked, tmp_path):
    assert isinstance(chunked, ChunkedDataset) and chunked.n == 30 and chunked.sizes == (12, 12, 6)
    whole = chunked.load()
    single = load_dataset(build_dataset(tmp_path / "single.npz", 30, seed=5, chunk=12))
    np.testing.assert_array_equal(whole.vertices, single.vertices)  # body i depends on (seed, i) only
    assert [len(c.vertices) for c in chunked.chunks()] == [12, 12, 6]
    # An interrupted chunked build resumes with its finished chunks, and is then complete.
    folder = tmp_path / "interrupted"

    def stop(done, n):
        if done >= 12:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_dataset(folder, 30, seed=5, chunk=12, on_progress=stop)
    with pytest.raises(DatasetError, match="not a finished chunked dataset"):
        load_dataset(folder)
    seen = []
    build_dataset(folder, 30, seed=5, chunk=12, on_progress=lambda d, n: seen.append(d))
    assert seen == [0, 12, 24, 30]  # the first chunk came from disk (it reports as it is reached)
    np.testing.assert_array_equal(load_dataset(folder).load().vertices, single.vertices)
    with pytest.raises(DatasetError, match="holds a build with other arguments"):
        build_dataset(folder, 31, seed=5, chunk=12)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="other files in it"):
        build_dataset(tmp_path / "busy", 30)


def test_a_damaged_chunk_is_found_when_read(chunked, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(chunked.path, copy)
    data = (copy / "chunk-0000012.npz").read_bytes()
    (copy / "chunk-0000012.npz").write_bytes(data[:-100] + bytes(100))
    damaged = load_dataset(copy)
    with pytest.raises(DatasetError):
        list(damaged.chunks())
    (copy / "chunk-0000024.npz").unlink()
    with pytest.raises(DatasetError, match="lacks chunks"):
        load_dataset(copy)


def test_the_pca_by_blocks_is_the_pca_in_memory():
    rng = np.random.default_rng(0)
    data = (rng.standard_normal((300, 30)) @ rng.standard_normal((30, 2000))).astype(np.float32) + 3
    mean, comps, coeffs, sing = randomized_pca(data.copy(), 12)
    c2, b2, s2 = randomized_pca_blocks(lambda: (data[i : i + 64] for i in range(0, 300, 64)), 300, mean, 12)
    sign = np.sign((comps * c2).sum(axis=0))  # components up to sign
    np.testing.assert_allclose(c2 * sign, comps, atol=1e-5)
    np.testing.assert_allclose(b2 * sign, coeffs, atol=1e-4 * np.abs(coeffs).max())
    np.testing.assert_allclose(s2, sing, rtol=1e-6)
    with pytest.raises(ValueError, match="the blocks hold 256 rows, expected 300"):
        randomized_pca_blocks(lambda: (data[i : i + 64] for i in range(0, 256, 64)), 300, mean, 12)


def test_a_streamed_training_gives_the_model_trained_in_memory(chunked, tmp_path):
    kw = dict(n_components=8, calibrate=False)  # the plain mappings: calibration is a step after
    streamed = sj.SpringModel.train(chunked, scratch=tmp_path, **kw)
    assert list(tmp_path.iterdir()) == []  # the scratch file is gone
    in_memory = sj.SpringModel.train(chunked.load(), **kw)
    sign = np.sign((np.asarray(streamed.pca_basis) * np.asarray(in_memory.pca_basis)).sum(axis=1, keepdims=True))
    np.testing.assert_allclose(np.asarray(streamed.pca_basis) * sign, in_memory.pca_basis, atol=1e-6)
    for name in ("mean_parameters", "cov_parameters", "range_measurements"):
        np.testing.assert_array_equal(getattr(streamed, name), getattr(in_memory, name), err_msg=name)
    for name in ("global_basis", "global_offset", "local_basis", "local_offset", "pca_offset", "pca_std"):
        a, b = np.asarray(getattr(streamed, name)), np.asarray(getattr(in_memory, name))
        np.testing.assert_allclose(a, b, atol=2e-5 * np.abs(b).max(), err_msg=name)
