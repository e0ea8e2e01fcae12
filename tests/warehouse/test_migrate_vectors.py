"""Format 3 -> 4: the cache's vectors leave DuckDB for their files, exactly, and the rows keep
their keys; a failed attempt leaves nothing that the next one trips over."""

from __future__ import annotations

import numpy as np

from tests.warehouse.test_migrations import build
from zsbr.storage import db, vectors
from zsbr.storage.warehouse import FORMAT_VERSION, Warehouse

KEYS = [("d", f"ep_{e}", s, "cam") for e in range(3) for s in (4, 9)]


def format_3_cache(warehouse: Warehouse, rng) -> dict:
    con = build(warehouse, 3)
    expected = {"boxes": {}, "crops": {}, "frame_embeds": {}}
    for key in KEYS:
        for model in ("owl_a", "owl_b"):
            for rank in range(2):
                v = rng.standard_normal(8).astype(np.float32)
                con.execute(
                    "INSERT INTO boxes VALUES (?, ?, ?, ?, ?, ?, 0, [0.5, 0.5, 0.1, 0.1], [1, 1, 2, 2], NULL, ?, -1, 1)",
                    [*key, model, rank, v.tolist()],
                )
                expected["boxes"][(*key, model, rank)] = v
        v = rng.standard_normal(4).astype(np.float32)
        con.execute("INSERT INTO crops VALUES (?, ?, ?, ?, 'owl_a', 0, 'clip', [1, 1, 2, 2], ?)", [*key, v.tolist()])
        expected["crops"][(*key, "clip")] = v
        v = rng.standard_normal(4).astype(np.float32)
        con.execute("INSERT INTO frame_embeds VALUES (?, ?, ?, ?, 'clip', ?)", [*key, v.tolist()])
        expected["frame_embeds"][(*key, "clip")] = v
    con.close()
    return expected


def test_vectors_move_to_their_files_exactly(tmp_path):
    warehouse = Warehouse(tmp_path / "w")
    expected = format_3_cache(warehouse, np.random.default_rng(0))
    # What a killed earlier attempt may have left: bytes no vector_files row counts.
    stale = vectors.vectors_dir(warehouse.root) / vectors.file_name("boxes", "owl_a", "fp32")
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"\xff" * 1000)
    db.refresh_views(warehouse)
    with db.read(warehouse) as con:
        assert con.execute("SELECT value FROM zsbr_meta WHERE key = 'format_version'").fetchall() == [
            (str(FORMAT_VERSION),)
        ]
        frame_ids = dict(
            con.execute("SELECT (dataset, episode_id, step_index, camera), frame_id FROM frame_keys").fetchall()
        )
        assert len(frame_ids) == len(KEYS) and sorted(frame_ids.values()) == list(range(1, len(KEYS) + 1))
        for table, model, extra in (
            ("boxes", "detector_key", ", rank"),
            ("crops", "clip_key", ""),
            ("frame_embeds", "clip_key", ""),
        ):
            got = con.sql(
                f"SELECT dataset, episode_id, step_index, camera, frame_id, {model}{extra}, vector_id "
                f"FROM {table} ORDER BY ALL"
            ).to_arrow_table()
            assert got.num_rows == len(expected[table])
            found = vectors.of_rows(con, table, got)
            for i, row in enumerate(got.to_pylist()):
                key = (row["dataset"], row["episode_id"], row["step_index"], row["camera"])
                assert row["frame_id"] == frame_ids[key]
                rest = (row[model], row["rank"]) if table == "boxes" else (row[model],)
                np.testing.assert_array_equal(found[i], expected[table][(*key, *rest)])
        assert con.execute(
            "SELECT count(*) FROM duckdb_constraints() WHERE table_name IN ('boxes', 'crops', "
            "'frame_embeds') AND constraint_type = 'PRIMARY KEY'"
        ).fetchall() == [(0,)]
