"""The vector files (zsbr.storage.vectors): what a commit appends reads back as stored, in every
storage dtype; a commit that fails leaves nothing a reader sees, and the next one writes over it."""

from __future__ import annotations

import numpy as np
import pytest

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
