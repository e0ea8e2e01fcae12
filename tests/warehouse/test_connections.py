"""A writer's connection: row groups of ROW_GROUP_ROWS (large appends skip the WAL), and the
connections of one process sharing its writer, as DuckDB's instance cache shares a file."""

from __future__ import annotations

from pathlib import Path

from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

LONG = "owlvit:owlvit-base-patch32:0123456789ab:fp32"  # a model key's length


def _append(con, warehouse: Warehouse, rows: int) -> int:
    """Append `rows` rows of a long constant string in one transaction; the WAL's bytes after."""
    with db.transaction(con):
        con.execute("INSERT INTO appended SELECT $key, range FROM range($rows)", {"key": LONG, "rows": rows})
    wal = Path(f"{warehouse.db_path}.wal")
    return wal.stat().st_size if wal.exists() else 0


def test_a_writer_appends_a_row_group_straight_to_the_file_and_fewer_rows_to_the_wal(tmp_path):
    warehouse = Warehouse(tmp_path / "warehouse")
    with db.write(warehouse) as con:
        con.execute("CREATE TABLE appended (model_key VARCHAR, i BIGINT)")
        con.execute("CHECKPOINT")
        uncompressed = db.ROW_GROUP_ROWS * (len(LONG) + 8)
        below = _append(con, warehouse, db.ROW_GROUP_ROWS - 2048)
        assert below > uncompressed / 2, "an append below a row group is logged row by row"
        con.execute("CHECKPOINT")
        at = _append(con, warehouse, 2 * db.ROW_GROUP_ROWS)
        assert at < uncompressed / 20, f"{at} bytes of WAL for two whole row groups"
        groups = con.execute("SELECT count(DISTINCT row_group_id) FROM pragma_storage_info('appended')").fetchall()
        assert groups[0][0] >= 2
    with db.read(warehouse) as con:
        assert con.execute("SELECT count(*) FROM appended").fetchall()[0][0] == 3 * db.ROW_GROUP_ROWS - 2048


def test_the_connections_of_one_process_share_its_open_writer(tmp_path):
    warehouse = Warehouse(tmp_path / "warehouse")
    with db.write(warehouse) as writer:
        writer.execute("CREATE TABLE shared_rows (i INTEGER)")
        writer.execute("INSERT INTO shared_rows VALUES (1), (2)")
        with db.read(warehouse) as reader:
            assert reader.execute("SELECT sum(i) FROM shared_rows").fetchall() == [(3,)]
        with db.write(warehouse) as nested:
            nested.execute("INSERT INTO shared_rows VALUES (3)")
        cursor = db.cursor(writer)
        try:
            assert cursor.execute("SELECT count(*) FROM shared_rows").fetchall() == [(3,)]
        finally:
            cursor.close()
    with db.read(warehouse) as reader:  # the writer closed: a reader opens the file itself
        assert reader.execute("SELECT sum(i) FROM shared_rows").fetchall() == [(6,)]
