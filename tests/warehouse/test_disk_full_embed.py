"""A disk that fills up during an embed, on a small filesystem of its own, through the real CLI:
one line, nothing committed lost, the warehouse sound, and a rerun after freeing space ends with
exactly the cache an embed on a roomy disk makes."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.fixtures.disk import fill
from tests.fixtures.ingested import LENGTHS
from tests.fixtures.models import pair_flags
from tests.processes import run_zsbr

CACHE = (
    "SELECT (SELECT count(*) FROM boxes) AS boxes, (SELECT count(*) FROM crops) AS crops, "
    "(SELECT count(*) FROM frame_embeds) AS frame_embeds, (SELECT count(*) FROM steps) AS steps"
)


def cache_counts(root) -> dict:
    done = run_zsbr("sql", CACHE, "--format", "json", "--warehouse", str(root))
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    return json.loads(done.stdout)


def embed(root, tiny_models):
    return run_zsbr(
        "embed",
        "--dataset",
        "demo",
        "--frames",
        "last",
        "--batch-size",
        "1",
        "--camera",
        "agentview",
        *pair_flags(tiny_models),
        "--warehouse",
        str(root),
    )


@pytest.mark.slow
def test_a_full_disk_during_an_embed_is_one_line_loses_nothing_and_a_rerun_completes(
    ingested, tiny_models, small_disk, tmp_path
):
    roomy = tmp_path / "roomy"
    shutil.copytree(ingested.root, roomy)
    done = embed(roomy, tiny_models)
    assert done.returncode == 0, done.stderr
    expected = cache_counts(roomy)
    assert expected["boxes"] and expected["steps"] == sum(LENGTHS)

    disk = small_disk(16)
    root = disk / "warehouse"
    shutil.copytree(ingested.root, root)
    filler = fill(disk, leave_bytes=2 << 20)

    done = embed(root, tiny_models)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and "a bug in zsbr" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, done.stderr
    assert errors[0].startswith("zsbr: error: the disk is full: no space left on device writing"), errors[0]
    assert str(root) in errors[0] and "rerun" in errors[0]

    partial = cache_counts(root)  # the warehouse opens, the sources answer, the cache is what was committed
    assert partial["steps"] == sum(LENGTHS)
    assert all(partial[t] <= expected[t] for t in ("boxes", "crops", "frame_embeds"))
    done = run_zsbr("check", "--warehouse", str(root))
    assert done.returncode == 0 and done.stdout.strip().endswith("all sound"), done.stdout + done.stderr

    filler.unlink()
    done = embed(root, tiny_models)
    assert done.returncode == 0, done.stderr
    assert cache_counts(root) == expected
    done = run_zsbr("check", "--warehouse", str(root))
    assert done.returncode == 0 and done.stdout.strip().endswith("all sound"), done.stdout + done.stderr
