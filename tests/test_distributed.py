"""springjax.distributed: batch work on Ray's local mode, with 2 workers."""

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import ray.cloudpickle

import springjax as sj
from springjax.distributed import RayExecutor
from springjax.population import sample_population
from springjax.registration import RegistrationSettings
from springjax.scans import ScanSettings, simulate_scan, write_scan

# The workers import functions by module; this module is not importable there, so its
# functions travel by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


@pytest.fixture(scope="module")
def executor():
    with RayExecutor(workers=2, retries=1) as ex:
        yield ex


def _crashes(folder: str, item: int) -> tuple[int, int]:
    """Kills its worker the first time it sees item 1, every time for item 2; item 3 raises."""
    flag = Path(folder) / f"tried-{item}"
    if item == 1 and not flag.exists():
        flag.write_text("")
        os._exit(3)
    if item == 2:
        os._exit(4)
    if item == 3:
        raise ValueError("a broken item")
    return item * 10, os.getpid()


def test_a_worker_that_dies_is_restarted_and_its_item_retried(executor, tmp_path):
    outcomes = {o.position: o for o in executor.map(_crashes, range(6), shared=str(tmp_path))}
    assert sorted(outcomes) == list(range(6))
    assert [outcomes[i].value[0] for i in (0, 1, 4, 5)] == [0, 10, 40, 50]  # item 1 on its second try
    assert outcomes[2].ok is False and outcomes[2].value.startswith("the worker died 2 times running this item")
    assert outcomes[3].ok is False and outcomes[3].value == "ValueError: a broken item"  # an exception: no retry
    assert executor.workers == 2  # the run kept its two workers
    again = list(executor.map(_crashes, [0, 5], shared=str(tmp_path)))
    assert sorted(o.value[0] for o in again) == [0, 50]


def test_register_many_on_two_workers_records_a_corrupt_scan_and_resumes(executor, small_model, tmp_path):
    body = np.asarray(sample_population(1, seed=4242).vertices[0])
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(2):
        write_scan(scans / f"s{i}.ply", simulate_scan(body, seed=i, settings=ScanSettings(n_points=4000, markers=True)))
    (scans / "corrupt.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x00")
    out = tmp_path / "out"
    settings = RegistrationSettings(stiffness=(10.0, 3.0), coarse_iterations=2)
    seen = []
    paths = sj.register_many(
        sj.load_template(), scans, out, model=small_model, settings=settings, executor=executor,
        on_progress=lambda i, n, msg: seen.append((i, n, msg)),
    )  # fmt: skip
    assert sorted(p.name for p in paths) == ["s0.obj", "s1.obj"] and [s[0] for s in seen] == [1, 2, 3]
    records = {p.name.split(".")[0]: json.loads(p.read_text()) for p in out.glob("*.registration.json")}
    assert records["corrupt"]["success"] is False and "corrupt.ply" in records["corrupt"]["scan"]
    for name in ("s0", "s1"):
        assert records[name]["success"], records[name]["message"]
        assert records[name]["mean_residual_m"] < 0.01
    # A rerun on the engine finds everything done.
    seen.clear()
    sj.register_many(
        sj.load_template(), scans, out, model=small_model, settings=settings, executor=executor,
        on_progress=lambda i, n, msg: seen.append(msg),
    )  # fmt: skip
    assert sum("done before" in m for m in seen) == 2 and sum("failed before" in m for m in seen) == 1


def test_an_executor_checks_its_arguments():
    with pytest.raises(sj.InputError, match="workers must be a positive whole number"):
        RayExecutor(workers=0)
    with pytest.raises(sj.InputError, match="retries must be"):
        RayExecutor(retries=-1)
    with pytest.raises(sj.InputError, match="not started"):
        list(RayExecutor(workers=1).map(len, ["x"]))
