"""A disk that fills up during an ingest, on a small filesystem of its own, through the real CLI.

The ingest ends with one line naming the partition and the full disk; what was committed before
still answers; nothing half-written is visible; once space is freed a rerun gives exactly the
rows an ingest into a roomy warehouse gives.
"""

from __future__ import annotations

import json

import pytest

from tests.fixtures.disk import fill
from tests.fixtures.robomimic import write_robomimic_hdf5
from tests.processes import run_zsbr
from zsbr.storage.warehouse import STAGING_DIR

BIG = dict(lengths=[20] * 20, image_size=84)  # ~8.5 MB of frames: more than the disk has left
SMALL = dict(lengths=[5, 6], image_size=48)
COUNTS = (
    "SELECT dataset, (SELECT count(*) FROM episodes e WHERE e.dataset = d.dataset) AS episodes, "
    "(SELECT count(*) FROM steps s WHERE s.dataset = d.dataset) AS steps, "
    "(SELECT count(*) FROM frames f WHERE f.dataset = d.dataset) AS frames "
    "FROM (SELECT DISTINCT dataset FROM episodes) d ORDER BY dataset"
)


def counts(root) -> dict:
    done = run_zsbr("sql", COUNTS, "--format", "json", "--warehouse", str(root))
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    return {row.pop("dataset"): row for row in map(json.loads, done.stdout.splitlines())}


def ingest(root, path, dataset: str):
    return run_zsbr("ingest", "robomimic", str(path), "--dataset", dataset, "--warehouse", str(root))


@pytest.mark.slow
def test_a_full_disk_during_an_ingest_is_one_line_loses_nothing_and_a_rerun_completes(small_disk, tmp_path):
    big = write_robomimic_hdf5(tmp_path / "big.hdf5", **BIG)
    small = write_robomimic_hdf5(tmp_path / "small.hdf5", **SMALL)
    roomy = tmp_path / "roomy"
    for path, dataset in ((small, "small"), (big, "big")):
        assert ingest(roomy, path, dataset).returncode == 0
    expected = counts(roomy)

    disk = small_disk(16)
    root = disk / "warehouse"
    done = ingest(root, small, "small")
    assert done.returncode == 0, done.stderr
    filler = fill(disk, leave_bytes=3 << 20)

    done = ingest(root, big, "big")
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and "a bug in zsbr" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, done.stderr
    partition = next(iter((roomy / "sources" / "big").iterdir())).name
    assert errors[0].startswith(
        f"zsbr: error: the disk is full: no space left on device writing {root / 'sources' / 'big' / partition} "
        "(it had reached "
    ), errors[0]
    assert "free there now" in errors[0] and "rerun" in errors[0]

    assert counts(root) == {"small": expected["small"]}  # what was committed before still answers
    assert not (root / "sources" / "big").exists()  # nothing half-written for a reader to find
    assert list((root / STAGING_DIR).iterdir()) == []  # and nothing left in staging
    done = run_zsbr("check", "--warehouse", str(root))
    assert done.returncode == 0 and done.stdout.strip().endswith("all sound"), done.stdout + done.stderr

    filler.unlink()
    done = ingest(root, big, "big")
    assert done.returncode == 0, done.stderr
    assert counts(root) == expected
