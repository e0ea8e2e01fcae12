"""The vector files (zsbr.storage.vectors): what a commit appends reads back as stored, in every
storage dtype; a commit that fails leaves nothing a reader sees, and the next one writes over it;
a scan's batches mapped on threads come back in order."""

from __future__ import annotations

import time

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from zsbr.errors import ZsbrError
from zsbr.storage import db, vectors
from zsbr.storage.warehouse import Warehouse


@pytest.mark.parametrize("dtype, atol", [("fp32", 0.0), ("fp16", 1e-3), ("int8", 1.5e-2)])
def test_appended_vectors_read_back_as_stored(tmp_path, dtype, atol):
    warehouse = Warehouse(tmp_path / "w")
    rng = np.random.default_rng(0)
    first, second = rng.standard_normal((5, 24)).astype(np.float32), rng.standard_normal((3, 24)).astype(np.float32)
    with db.write(warehouse) as con:
        with db.transaction(con):
            assert list(vectors.append(con, warehouse.root, "crops", "clip:x", first, dtype)) == list(range(5))
        with pytest.raises(RuntimeError), db.transaction(con):  # a commit that fails after its append
            vectors.append(con, warehouse.root, "crops", "clip:x", rng.standard_normal((7, 24)), dtype)
            raise RuntimeError("the rows' insert failed")
        with db.transaction(con):
            assert list(vectors.append(con, warehouse.root, "crops", "clip:x", second, None)) == [5, 6, 7]
        with pytest.raises(ZsbrError, match="stored as"):
            vectors.append(con, warehouse.root, "crops", "clip:x", second, "fp32" if dtype != "fp32" else "fp16")
    with db.read(warehouse) as con:
        stored = vectors.open_file(con, warehouse.root, "crops", "clip:x")
        assert len(stored) == 8 and stored.path.stat().st_size == 8 * vectors.row_bytes(dtype, 24)
        got = stored.rows([0, 1, 2, 3, 4, 5, 6, 7])
        np.testing.assert_allclose(got, np.concatenate([first, second]), atol=atol * np.abs(first).max(), rtol=0)
        np.testing.assert_array_equal(stored.rows([6, 1]), got[[6, 1]])
        np.testing.assert_allclose(stored.dot([2, 7], first[0]), got[[2, 7]] @ first[0], rtol=1e-5, atol=1e-5)
        with pytest.raises(ZsbrError, match="outside"):
            stored.rows([8])


def test_map_batches_keeps_order_takes_few_batches_ahead_and_waits_for_its_workers(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    blas_before = [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"]
    taken, blas_inside = [], set()

    def batches():
        for i in range(50):
            taken.append(i)
            yield i

    def square(i):
        time.sleep(0.001 * (i % 3))  # out of order, if the map let them be
        blas_inside.update(info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas")
        return i * i

    results = []
    for value in vectors.map_batches(square, batches()):
        results.append(value)
        assert len(taken) - len(results) <= 2 * 3  # two batches a thread in flight, not the scan
    assert results == [i * i for i in range(50)]
    assert blas_inside <= {1}  # every product on one BLAS thread while the map runs
    assert [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"] == blas_before

    finished = []

    def slow_or_failing(i):
        if i == 4:
            raise ValueError("batch 4 is damaged")
        time.sleep(0.05)
        finished.append(i)

    with pytest.raises(ValueError, match="batch 4 is damaged"):
        list(vectors.map_batches(slow_or_failing, range(20)))
    count = len(finished)
    time.sleep(0.3)
    assert len(finished) == count < 20  # no worker ran on after the error reached the caller
