"""Migrations: each step brings a warehouse from format N to N + 1 (zsbr.storage.db runs them,
each in one transaction, on the first write connection to an older warehouse).

Which formats keep their migrations: formats 1 to 3, all pre-release, and each later format adds
its own. The embedding cache in an old warehouse took hours of GPU time to compute, so an old
warehouse is migrated, never refused as too old (tests/warehouse/test_migrations.py checks that
every format below FORMAT_VERSION has its step). The formats:

- 1: zsbr up to commit c0a0d5a, before the format was stored: the derived tables of FORMAT_TABLES[1],
  embed run logs in tables/embed/<dataset>/runs.jsonl, staging without owners.
- 2: from 04c78f2: the zsbr_meta table, job-owned staging, and (from 0f92e51) embed_runs, filled
  from the old run logs.
- 3: from 7e270ad: tasks rows carry their parsed score aggregation (aggregate, last_n), retrievals
  rows name the frame and box each decision shows, retrieval_tasks records the task that decided.
- 4: the cache's vectors in files under vectors/ (vector_files), cache rows with vector_id and an
  integer frame_id (frame_keys), no primary-key indexes on the cache tables and retrievals, frame_scores.
- 5: the search tables: vector_indexes (approximate indexes under indexes/), searches and
  search_hits (`zsbr search`).
- 6: success over time: tasks rows carry their retrieval unit and curve settings (unit,
  smooth_frames, enter_margin, exit_margin, min_frames); the segments table; sub-goal sequences
  (sequences) and their aligned spans (subgoal_spans).
- 7: a task's frame scores and its decisions as numbers under integer scopes: frame_score_rows
  (scope_id, the scores, each frame's recency) under frame_score_scopes (task, models, dataset,
  camera, computed_at), and retrieval_rows (retrieval_id, the episode, its decision) under
  retrieval_scopes (task, dataset, models, camera, computed_at); frame_scores and retrievals
  become the views of sql/scores/frame_scores.sql and sql/decisions/retrievals.sql that join them.

Every step is frozen code, written for its format: it runs the CREATE TABLE statements of the
tables as they were at that format (FORMAT_TABLES, from schemas/*.json at the commits above) and
its own private copy of any parsing it needs, never today's schemas/, zsbr.storage.db or a layer
above. Today's code may change what it validates and how tables look; an old warehouse must still
migrate the way it did when the step was written. So this module imports only the standard
library, duckdb, pyarrow, numpy and zsbr.errors (tests/test_layering.py checks it), and a step, once
written, is not edited: a new format adds FORMAT_TABLES[N + 1] (built from FORMAT_TABLES[N]) and
a step `_migrate_N_to_N+1`, registered in MIGRATIONS. FORMAT_TABLES[FORMAT_VERSION] creates the
tables schemas/ declares today, and a migrated warehouse has the tables of a new one
(tests/warehouse/test_migrations.py checks both: schemas/ cannot change without a new format).

A step gets (con, warehouse): a read-write DuckDB connection inside the step's transaction, and
the zsbr.storage.warehouse.Warehouse (a step reads only its `root`, and names the paths of its
format itself).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from zsbr.errors import ZsbrError


def _create(table: str, *parts: str) -> str:
    """A frozen CREATE TABLE statement from its column (and key) clauses."""
    return f'CREATE TABLE IF NOT EXISTS "{table}" ({", ".join(parts)})'


# Column clauses several formats' statements share (each, once written, frozen like the rest).
_RETRIEVAL = (
    '"task" VARCHAR NOT NULL, "dataset" VARCHAR NOT NULL, "episode_id" VARCHAR NOT NULL, '
    '"margin" FLOAT, "detected" BOOLEAN NOT NULL, "retrieved" BOOLEAN NOT NULL, '
    '"detector_key" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL'
)
_RETRIEVAL_FRAME_3 = '"camera" VARCHAR, "step_index" INTEGER, "rank" INTEGER, "score" FLOAT, "is_whole_image" BOOLEAN'
_RETRIEVALS_KEY = 'PRIMARY KEY ("task", "dataset", "episode_id")'
_COMPUTED_AT = '"computed_at" TIMESTAMP WITH TIME ZONE NOT NULL'
_TASK_PROMPTS = (
    '"name" VARCHAR NOT NULL, "detect_prompts" VARCHAR[] NOT NULL, "success_prompts" VARCHAR[] NOT NULL, '
    '"failure_prompts" VARCHAR[] NOT NULL, "detector" VARCHAR NOT NULL, "clip" VARCHAR NOT NULL, '
    '"threshold" FLOAT NOT NULL, "frame_rule" VARCHAR NOT NULL'
)
_TASK_RULES = '"crop" VARCHAR NOT NULL, "no_detection_rule" VARCHAR NOT NULL, "origin" VARCHAR NOT NULL'

# The CREATE TABLE statements of each format's derived tables in zsbr.duckdb, frozen.
FORMAT_TABLES: dict[int, dict[str, str]] = {}

FORMAT_TABLES[1] = {  # schemas/*.json at c0a0d5a
    "boxes": """
        CREATE TABLE IF NOT EXISTS "boxes" (
            "dataset" VARCHAR NOT NULL, "episode_id" VARCHAR NOT NULL, "step_index" INTEGER NOT NULL,
            "camera" VARCHAR NOT NULL, "detector_key" VARCHAR NOT NULL, "rank" INTEGER NOT NULL,
            "patch_index" INTEGER NOT NULL, "box_cxcywh" FLOAT[] NOT NULL, "box_xyxy" FLOAT[] NOT NULL,
            "objectness" FLOAT, "class_embed" FLOAT[] NOT NULL, "logit_shift" FLOAT NOT NULL,
            "logit_scale" FLOAT NOT NULL,
            PRIMARY KEY ("dataset", "episode_id", "step_index", "camera", "detector_key", "rank")
        )""",
    "crops": """
        CREATE TABLE IF NOT EXISTS "crops" (
            "dataset" VARCHAR NOT NULL, "episode_id" VARCHAR NOT NULL, "step_index" INTEGER NOT NULL,
            "camera" VARCHAR NOT NULL, "detector_key" VARCHAR NOT NULL, "rank" INTEGER NOT NULL,
            "clip_key" VARCHAR NOT NULL, "crop_xyxy" INTEGER[] NOT NULL, "image_embed" FLOAT[] NOT NULL,
            PRIMARY KEY ("dataset", "episode_id", "step_index", "camera", "detector_key", "rank", "clip_key")
        )""",
    "frame_embeds": """
        CREATE TABLE IF NOT EXISTS "frame_embeds" (
            "dataset" VARCHAR NOT NULL, "episode_id" VARCHAR NOT NULL, "step_index" INTEGER NOT NULL,
            "camera" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL, "image_embed" FLOAT[] NOT NULL,
            PRIMARY KEY ("dataset", "episode_id", "step_index", "camera", "clip_key")
        )""",
    "models": """
        CREATE TABLE IF NOT EXISTS "models" (
            "model_key" VARCHAR NOT NULL, "kind" VARCHAR NOT NULL, "family" VARCHAR NOT NULL,
            "name_or_path" VARCHAR NOT NULL, "weights_sha256" VARCHAR NOT NULL, "dtype" VARCHAR NOT NULL,
            "embed_dim" INTEGER NOT NULL, "image_size" INTEGER NOT NULL, "is_tiny_random" BOOLEAN NOT NULL,
            "created_at" TIMESTAMP WITH TIME ZONE NOT NULL, PRIMARY KEY ("model_key")
        )""",
    "prompts": """
        CREATE TABLE IF NOT EXISTS "prompts" (
            "model_key" VARCHAR NOT NULL, "text" VARCHAR NOT NULL, "text_embed" FLOAT[] NOT NULL,
            "created_at" TIMESTAMP WITH TIME ZONE NOT NULL, PRIMARY KEY ("model_key", "text")
        )""",
    "retrievals": _create("retrievals", _RETRIEVAL, _COMPUTED_AT, _RETRIEVALS_KEY),
    "tasks": _create(
        "tasks",
        _TASK_PROMPTS,
        '"camera" VARCHAR',
        _TASK_RULES,
        '"created_at" TIMESTAMP WITH TIME ZONE NOT NULL',
        'PRIMARY KEY ("name")',
    ),
}

FORMAT_TABLES[2] = {  # schemas/*.json at 0f92e51 (to 7e270ad^): format 1's, and embed_runs
    **FORMAT_TABLES[1],
    "embed_runs": """
        CREATE TABLE IF NOT EXISTS "embed_runs" (
            "run_id" VARCHAR NOT NULL, "dataset" VARCHAR NOT NULL, "camera" VARCHAR NOT NULL,
            "frames" VARCHAR NOT NULL, "detector_key" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL,
            "top_k" INTEGER NOT NULL, "k_crop" INTEGER NOT NULL, "all_patches" BOOLEAN NOT NULL,
            "boxes_per_frame" INTEGER, "ranking" VARCHAR, "ranking_prompts" VARCHAR[],
            "status" VARCHAR NOT NULL, "count_selected" BIGINT, "count_planned" BIGINT,
            "count_box_frames" BIGINT, "count_extended" BIGINT, "boxes_written" BIGINT,
            "crops_written" BIGINT, "frame_embeds_written" BIGINT, "started_at" TIMESTAMP WITH TIME ZONE,
            "finished_at" TIMESTAMP WITH TIME ZONE, "zsbr_version" VARCHAR, PRIMARY KEY ("run_id")
        )""",
}

FORMAT_TABLES[3] = {  # schemas/*.json at 7e270ad: tasks and retrievals gain columns, retrieval_tasks
    **FORMAT_TABLES[2],
    "retrieval_tasks": """
        CREATE TABLE IF NOT EXISTS "retrieval_tasks" (
            "task" VARCHAR NOT NULL, "dataset" VARCHAR NOT NULL, "definition" VARCHAR NOT NULL,
            "computed_at" TIMESTAMP WITH TIME ZONE NOT NULL, PRIMARY KEY ("task", "dataset")
        )""",
    "retrievals": _create("retrievals", _RETRIEVAL, _RETRIEVAL_FRAME_3, _COMPUTED_AT, _RETRIEVALS_KEY),
    "tasks": _create(
        "tasks",
        _TASK_PROMPTS,
        '"aggregate" VARCHAR NOT NULL, "last_n" INTEGER, "camera" VARCHAR',
        _TASK_RULES,
        '"created_at" TIMESTAMP WITH TIME ZONE NOT NULL',
        'PRIMARY KEY ("name")',
    ),
}

# Format 2's key/value table (format_version, views_fingerprint).
_META_TABLE_2 = "CREATE TABLE IF NOT EXISTS zsbr_meta (key VARCHAR PRIMARY KEY, value VARCHAR NOT NULL)"


def _tables(con) -> set[str]:
    return {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main'").fetchall()}


# --- 1 -> 2 ----------------------------------------------------------------------------------


def _migrate_1_to_2(con, warehouse) -> None:
    """Format 2 adds the meta table, job-owned staging (zsbr.storage.warehouse.Warehouse.recover
    clears format 1's ownerless staging) and embed_runs, filled from the old run logs."""
    con.execute(_META_TABLE_2)
    for create in FORMAT_TABLES[2].values():  # a table format 1 lacked (never written) is created empty
        con.execute(create)
    import_legacy_runs(con, warehouse)


# Format 1's run logs: one JSON line {"config": EmbedConfig, "summary": EmbedSummary} per embed run.
_LEGACY_RUN_LOGS = "tables/embed/*/runs.jsonl"
_EMBED_RUNS_2 = (
    "run_id",
    "dataset",
    "camera",
    "frames",
    "detector_key",
    "clip_key",
    "top_k",
    "k_crop",
    "all_patches",
    "boxes_per_frame",
    "ranking",
    "ranking_prompts",
    "status",
    "count_selected",
    "count_planned",
    "count_box_frames",
    "count_extended",
    "boxes_written",
    "crops_written",
    "frame_embeds_written",
    "started_at",
    "finished_at",
    "zsbr_version",
)


def import_legacy_runs(con, warehouse) -> int:
    """Load format 1's run logs (tables/embed/<dataset>/runs.jsonl) into format 2's embed_runs.

    Best effort: a line that cannot be read is skipped. Ids are derived from the file and line, so
    importing twice adds nothing. The logs recorded no timestamps and no ranking prompts: OWLv2
    runs are recorded as ranked by objectness, OWL-ViT v1 runs with an unrecorded ranking (NULL).
    The files are left where they are. Returns the rows added.
    """
    con.execute(FORMAT_TABLES[2]["embed_runs"])
    rows = []
    for path in sorted(Path(warehouse.root).glob(_LEGACY_RUN_LOGS)):
        try:
            lines = path.read_text().splitlines()
        except (OSError, UnicodeDecodeError):
            continue
        for number, line in enumerate(lines):
            try:
                rows.append(_legacy_run_row(json.loads(line), f"{path.parent.name}/{number}:{line}"))
            except (ValueError, KeyError, TypeError, AttributeError):
                continue
    columns = ", ".join(f'"{c}"' for c in _EMBED_RUNS_2)
    marks = ", ".join("?" for _ in _EMBED_RUNS_2)
    added = 0
    for row in rows:
        inserted = con.execute(f"INSERT INTO embed_runs ({columns}) VALUES ({marks}) ON CONFLICT DO NOTHING", row)
        added += inserted.fetchall()[0][0]
    return added


def _legacy_run_row(entry: dict, identity: str) -> list:
    """One run log line as an embed_runs row (values in _EMBED_RUNS_2 order); raises on a bad line."""
    config, summary = entry["config"], entry["summary"]
    counts = summary.get("counts") or {}
    text = {key: _text(summary[key]) for key in ("dataset", "camera", "frames", "detector_key", "clip_key")}
    ranking = "objectness" if text["detector_key"].startswith("owlv2:") else None
    return [
        "legacy-" + hashlib.sha256(identity.encode()).hexdigest()[:20],
        text["dataset"],
        text["camera"],
        text["frames"],
        text["detector_key"],
        text["clip_key"],
        int(config["top_k"]),
        int(config["k_crop"]),
        bool(config["all_patches"]),
        None,
        ranking,
        None,
        "done",  # boxes_per_frame, ranking, ranking_prompts, status
        _count(summary.get("count_selected")),
        _count(summary.get("count_planned")),
        None,
        None,  # count_box_frames, count_extended
        _count(counts.get("boxes")),
        _count(counts.get("crops")),
        _count(counts.get("frame_embeds")),
        None,
        None,
        None,  # started_at, finished_at, zsbr_version
    ]


def _text(value) -> str:
    if not isinstance(value, str):
        raise TypeError(f"expected a string, got {value!r}")
    return value


def _count(value) -> int | None:
    return None if value is None else int(value)


# --- 2 -> 3 ----------------------------------------------------------------------------------


def _migrate_2_to_3(con, warehouse) -> None:
    """Format 3: tasks rows carry their parsed score aggregation (aggregate, last_n); retrievals
    rows name the frame and box each decision shows (NULL in the rows written before); the task
    each retrieval was decided with is recorded in retrieval_tasks (none for the rows before)."""
    if "embed_runs" not in _tables(con):  # a format 2 written before embed_runs (04c78f2 to 0f92e51)
        import_legacy_runs(con, warehouse)

    stored = con.execute('SELECT "name", "frame_rule" FROM tasks').fetchall()
    parsed = [(name, *_aggregation_3(name, rule)) for name, rule in stored]
    con.execute("ALTER TABLE tasks RENAME TO tasks_format_2")
    con.execute(FORMAT_TABLES[3]["tasks"])
    if parsed:
        values = ", ".join("(?, ?, ?, ?::INTEGER)" for _ in parsed)
        con.execute(
            f"""
            INSERT INTO tasks
            SELECT t."name", t.detect_prompts, t.success_prompts, t.failure_prompts, t.detector, t.clip,
                   t.threshold, p.frame_rule, p.aggregate, p.last_n, t.camera, t.crop, t.no_detection_rule,
                   t.origin, t.created_at
            FROM tasks_format_2 t JOIN (VALUES {values}) p("name", frame_rule, aggregate, last_n) USING ("name")
            """,
            [value for row in parsed for value in row],
        )
    con.execute("DROP TABLE tasks_format_2")

    con.execute("ALTER TABLE retrievals RENAME TO retrievals_format_2")
    con.execute(FORMAT_TABLES[3]["retrievals"])
    con.execute("INSERT INTO retrievals BY NAME SELECT * FROM retrievals_format_2")
    con.execute("DROP TABLE retrievals_format_2")
    con.execute(FORMAT_TABLES[3]["retrieval_tasks"])


def _aggregation_3(task: str, frame_rule: str) -> tuple[str, str, int | None]:
    """A stored frame rule as format 3 parsed it (zsbr/frames.py ScoreAggregation at 7e270ad):
    (the rule as format 3 writes it, aggregate, last_n). Format 2 stored last | max | mean_last:N."""
    kind, _, arg = str(frame_rule).partition(":")
    if kind == "last" and not arg:
        return "last", "mean", 1
    if kind == "max" and not arg:
        return "max", "max", None
    if kind == "mean_last" and arg.isdigit() and int(arg) >= 1:
        n = int(arg)
        return ("last" if n == 1 else f"mean_last:{n}"), "mean", n
    raise ZsbrError(
        f"cannot migrate the tasks row of {task!r}: frame rule {frame_rule!r} is not last, max or mean_last:N "
        "(N >= 1); correct it in zsbr.duckdb (the DuckDB CLI), then migrate again"
    )


# --- 3 -> 4 ----------------------------------------------------------------------------------

_KEY_4 = '"dataset" VARCHAR NOT NULL, "episode_id" VARCHAR NOT NULL, "step_index" INTEGER NOT NULL, "camera" VARCHAR NOT NULL'
FORMAT_TABLES[4] = {  # schemas/*.json at the commit that made format 4: vectors in files, no key indexes
    **FORMAT_TABLES[3],
    "boxes": f"""
        CREATE TABLE IF NOT EXISTS "boxes" (
            {_KEY_4}, "frame_id" BIGINT NOT NULL, "detector_key" VARCHAR NOT NULL, "rank" INTEGER NOT NULL,
            "patch_index" INTEGER NOT NULL, "box_cxcywh" FLOAT[] NOT NULL, "box_xyxy" FLOAT[] NOT NULL,
            "objectness" FLOAT, "logit_shift" FLOAT NOT NULL, "logit_scale" FLOAT NOT NULL,
            "vector_id" BIGINT NOT NULL
        )""",
    "crops": f"""
        CREATE TABLE IF NOT EXISTS "crops" (
            {_KEY_4}, "frame_id" BIGINT NOT NULL, "detector_key" VARCHAR NOT NULL, "rank" INTEGER NOT NULL,
            "clip_key" VARCHAR NOT NULL, "crop_xyxy" INTEGER[] NOT NULL, "vector_id" BIGINT NOT NULL
        )""",
    "frame_embeds": f"""
        CREATE TABLE IF NOT EXISTS "frame_embeds" (
            {_KEY_4}, "frame_id" BIGINT NOT NULL, "clip_key" VARCHAR NOT NULL, "vector_id" BIGINT NOT NULL
        )""",
    "frame_keys": f"""
        CREATE TABLE IF NOT EXISTS "frame_keys" (
            "frame_id" BIGINT NOT NULL, {_KEY_4},
            PRIMARY KEY ("dataset", "episode_id", "step_index", "camera")
        )""",
    "vector_files": """
        CREATE TABLE IF NOT EXISTS "vector_files" (
            "table_name" VARCHAR NOT NULL, "model_key" VARCHAR NOT NULL, "file" VARCHAR NOT NULL,
            "dim" INTEGER NOT NULL, "dtype" VARCHAR NOT NULL, "count_vectors" BIGINT NOT NULL,
            PRIMARY KEY ("table_name", "model_key")
        )""",
    "retrievals": _create("retrievals", _RETRIEVAL, _RETRIEVAL_FRAME_3, _COMPUTED_AT),  # no key index
    "frame_scores": """
        CREATE TABLE IF NOT EXISTS "frame_scores" (
            "task" VARCHAR NOT NULL, "detector_key" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL,
            "dataset" VARCHAR NOT NULL, "camera" VARCHAR NOT NULL, "frame_id" BIGINT NOT NULL,
            "rank" INTEGER NOT NULL, "logit" FLOAT NOT NULL, "count_candidates" INTEGER NOT NULL,
            "crop_sim_success" FLOAT, "crop_sim_failure" FLOAT, "crop_margin" FLOAT,
            "frame_sim_success" FLOAT, "frame_sim_failure" FLOAT, "frame_margin" FLOAT,
            "computed_at" TIMESTAMP WITH TIME ZONE NOT NULL
        )""",
}
# Format 4's cache tables: the vector column each moves to a file, and whose model names the file.
_VECTORS_4 = {
    "boxes": ("class_embed", "detector_key"),
    "crops": ("image_embed", "clip_key"),
    "frame_embeds": ("image_embed", "clip_key"),
}
_BATCH_4 = 32_768


def _migrate_3_to_4(con, warehouse) -> None:
    """Format 4: the cache's vectors move out of DuckDB into one append-only fp32 file per (table,
    model) under vectors/ (vector_files counts the committed rows); cache rows carry vector_id and
    an integer frame_id (frame_keys); the cache tables and retrievals lose their primary-key
    indexes; a task's frame scores are stored in frame_scores (empty until its next retrieval).

    The files are written before the transaction commits: a failed or killed migration leaves
    bytes that no vector_files row counts, and the next attempt starts each file over."""
    for table in ("frame_keys", "vector_files", "frame_scores"):
        con.execute(FORMAT_TABLES[4][table])
    key = "dataset, episode_id, step_index, camera"
    con.execute(f"""
        INSERT INTO frame_keys
        SELECT row_number() OVER (ORDER BY {key}), {key}
        FROM (SELECT {key} FROM boxes UNION SELECT {key} FROM crops UNION SELECT {key} FROM frame_embeds)
    """)
    for table, (vector_column, model_column) in _VECTORS_4.items():
        con.execute(f'ALTER TABLE "{table}" RENAME TO "{table}_format_3"')
        con.execute(FORMAT_TABLES[4][table])
        models = [
            r[0] for r in con.execute(f'SELECT DISTINCT "{model_column}" FROM "{table}_format_3" ORDER BY 1').fetchall()
        ]
        for model_key in models:
            ids = _move_vectors_4(con, warehouse, table, vector_column, model_column, model_key)
            con.register("zsbr_vector_ids", ids)
            columns = [c for c in _columns(con, table) if c not in ("frame_id", "vector_id")]
            con.execute(f"""
                INSERT INTO "{table}" BY NAME
                SELECT {", ".join(f'o."{c}"' for c in columns)}, k.frame_id, v.vector_id
                FROM "{table}_format_3" o
                JOIN zsbr_vector_ids v ON v.row_id = o.rowid
                JOIN frame_keys k USING ({key})
                ORDER BY v.vector_id
            """)
            con.unregister("zsbr_vector_ids")
        con.execute(f'DROP TABLE "{table}_format_3"')
    con.execute('ALTER TABLE "retrievals" RENAME TO "retrievals_format_3"')
    con.execute(FORMAT_TABLES[4]["retrievals"])
    con.execute('INSERT INTO "retrievals" SELECT * FROM "retrievals_format_3"')
    con.execute('DROP TABLE "retrievals_format_3"')


def _columns(con, table: str) -> list[str]:
    return [
        r[0]
        for r in con.execute(
            "SELECT column_name FROM duckdb_columns() WHERE table_name = ? AND schema_name = 'main' ORDER BY column_index",
            [table],
        ).fetchall()
    ]


def _move_vectors_4(con, warehouse, table: str, vector_column: str, model_column: str, model_key: str):
    """Write one model's vectors of a format 3 table to its format 4 file, in frame-key order;
    record the file in vector_files; return (row_id, vector_id) of the old rows as Arrow."""
    name = f"{table}/{hashlib.sha256(model_key.encode()).hexdigest()[:20]}-fp32.bin"
    path = Path(warehouse.root) / "vectors" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = con.sql(
        f'SELECT rowid AS row_id, "{vector_column}" AS v FROM "{table}_format_3" WHERE "{model_column}" = $model '
        "ORDER BY dataset, episode_id, step_index, camera, rowid",
        params={"model": model_key},
    ).to_arrow_reader(_BATCH_4)
    row_ids, count, dim = [], 0, None
    with open(path, "wb") as out:  # from the start: what a failed attempt wrote goes
        for batch in rows:
            values = batch.column("v").flatten().to_numpy(zero_copy_only=False).astype("<f4")
            dim = dim or len(values) // max(batch.num_rows, 1)
            out.write(values.tobytes())
            row_ids.append(batch.column("row_id").to_numpy())
            count += batch.num_rows
        out.flush()
        os.fsync(out.fileno())
    con.execute("INSERT INTO vector_files VALUES (?, ?, ?, ?, 'fp32', ?)", [table, model_key, name, dim or 0, count])
    row_ids = np.concatenate(row_ids) if row_ids else np.zeros(0, np.int64)
    return pa.table({"row_id": row_ids, "vector_id": np.arange(count, dtype=np.int64)})


# --- 4 -> 5 ----------------------------------------------------------------------------------

FORMAT_TABLES[5] = {  # schemas/*.json at the commit that made format 5: the search tables
    **FORMAT_TABLES[4],
    "vector_indexes": """
        CREATE TABLE IF NOT EXISTS "vector_indexes" (
            "table_name" VARCHAR NOT NULL, "model_key" VARCHAR NOT NULL, "file" VARCHAR NOT NULL,
            "vector_file" VARCHAR NOT NULL, "count_vectors" BIGINT NOT NULL, "count_indexed" BIGINT NOT NULL,
            "factory" VARCHAR NOT NULL, "nprobe" INTEGER NOT NULL, "built_at" TIMESTAMP WITH TIME ZONE NOT NULL,
            PRIMARY KEY ("table_name", "model_key")
        )""",
    "searches": """
        CREATE TABLE IF NOT EXISTS "searches" (
            "search_id" VARCHAR NOT NULL, "mode" VARCHAR NOT NULL, "query" VARCHAR NOT NULL, "unit" VARCHAR NOT NULL,
            "dataset" VARCHAR NOT NULL, "camera" VARCHAR, "where_sql" VARCHAR, "top_k" INTEGER NOT NULL,
            "detector_key" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL, "is_tiny_random" BOOLEAN NOT NULL,
            "method" VARCHAR NOT NULL, "count_hits" INTEGER NOT NULL, "searched_at" TIMESTAMP WITH TIME ZONE NOT NULL,
            PRIMARY KEY ("search_id")
        )""",
    "search_hits": f"""
        CREATE TABLE IF NOT EXISTS "search_hits" (
            "search_id" VARCHAR NOT NULL, "rank" INTEGER NOT NULL, {_KEY_4}, "kind" VARCHAR NOT NULL,
            "box_rank" INTEGER, "box_xyxy" FLOAT[], "score" DOUBLE NOT NULL, "logit" DOUBLE, "num_steps" INTEGER,
            PRIMARY KEY ("search_id", "rank")
        )""",
}


def _migrate_4_to_5(con, warehouse) -> None:
    """Format 5: the search tables, empty (`zsbr index` and `zsbr search` fill them)."""
    for table in ("vector_indexes", "searches", "search_hits"):
        con.execute(FORMAT_TABLES[5][table])


# --- 5 -> 6 ----------------------------------------------------------------------------------

FORMAT_TABLES[6] = {  # schemas/*.json at the commit that made format 6: success over time
    **FORMAT_TABLES[5],
    "tasks": _create(
        "tasks",
        _TASK_PROMPTS,
        '"aggregate" VARCHAR NOT NULL, "last_n" INTEGER, "camera" VARCHAR',
        '"crop" VARCHAR NOT NULL, "no_detection_rule" VARCHAR NOT NULL',
        '"unit" VARCHAR NOT NULL, "smooth_frames" INTEGER NOT NULL, "enter_margin" DOUBLE NOT NULL',
        '"exit_margin" DOUBLE NOT NULL, "min_frames" INTEGER NOT NULL, "origin" VARCHAR NOT NULL',
        '"created_at" TIMESTAMP WITH TIME ZONE NOT NULL',
        'PRIMARY KEY ("name")',
    ),
    "segments": """
        CREATE TABLE IF NOT EXISTS "segments" (
            "task" VARCHAR NOT NULL, "dataset" VARCHAR NOT NULL, "episode_id" VARCHAR NOT NULL,
            "camera" VARCHAR NOT NULL, "detector_key" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL,
            "unit" VARCHAR NOT NULL, "segment_index" INTEGER NOT NULL, "start_step" INTEGER NOT NULL,
            "end_step" INTEGER NOT NULL, "count_frames" INTEGER NOT NULL, "score" DOUBLE NOT NULL,
            "rule" VARCHAR NOT NULL, "computed_at" TIMESTAMP WITH TIME ZONE NOT NULL
        )""",
    "sequences": """
        CREATE TABLE IF NOT EXISTS "sequences" (
            "name" VARCHAR NOT NULL, "subgoals" VARCHAR[] NOT NULL, "created_at" TIMESTAMP WITH TIME ZONE NOT NULL,
            PRIMARY KEY ("name")
        )""",
    "subgoal_spans": """
        CREATE TABLE IF NOT EXISTS "subgoal_spans" (
            "sequence" VARCHAR NOT NULL, "dataset" VARCHAR NOT NULL, "episode_id" VARCHAR NOT NULL,
            "camera" VARCHAR NOT NULL, "detector_key" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL,
            "position" INTEGER NOT NULL, "subgoal" VARCHAR NOT NULL, "start_step" INTEGER, "end_step" INTEGER,
            "count_frames" INTEGER NOT NULL, "count_holding" INTEGER NOT NULL, "reached" BOOLEAN NOT NULL,
            "computed_at" TIMESTAMP WITH TIME ZONE NOT NULL
        )""",
}


def _migrate_5_to_6(con, warehouse) -> None:
    """Format 6: tasks gain their unit and curve settings, each stored task the defaults (episode,
    one frame, margins 0, one frame): a retrieval decides as before. The segments, sequences and
    subgoal_spans tables, empty."""
    con.execute("ALTER TABLE tasks RENAME TO tasks_format_5")
    con.execute(FORMAT_TABLES[6]["tasks"])
    con.execute("""
        INSERT INTO tasks BY NAME
        SELECT *, 'episode' AS "unit", 1 AS "smooth_frames", 0.0 AS "enter_margin", 0.0 AS "exit_margin",
            1 AS "min_frames"
        FROM tasks_format_5
    """)
    con.execute("DROP TABLE tasks_format_5")
    for table in ("segments", "sequences", "subgoal_spans"):
        con.execute(FORMAT_TABLES[6][table])


# --- 6 -> 7 ----------------------------------------------------------------------------------

_SCOPE_7 = '"task", "detector_key", "clip_key", "dataset", "camera"'
_RETRIEVAL_SCOPE_7 = '"task", "dataset", "detector_key", "clip_key", "camera"'
FORMAT_TABLES[7] = {  # schemas/*.json at the commit that made format 7: scores and decisions under scopes
    **{table: create for table, create in FORMAT_TABLES[6].items() if table not in ("frame_scores", "retrievals")},
    "frame_score_scopes": """
        CREATE TABLE IF NOT EXISTS "frame_score_scopes" (
            "scope_id" BIGINT NOT NULL, "task" VARCHAR NOT NULL, "detector_key" VARCHAR NOT NULL,
            "clip_key" VARCHAR NOT NULL, "dataset" VARCHAR NOT NULL, "camera" VARCHAR NOT NULL,
            "computed_at" TIMESTAMP WITH TIME ZONE NOT NULL, PRIMARY KEY ("scope_id")
        )""",
    "frame_score_rows": """
        CREATE TABLE IF NOT EXISTS "frame_score_rows" (
            "scope_id" BIGINT NOT NULL, "frame_id" BIGINT NOT NULL, "rank" INTEGER NOT NULL,
            "logit" FLOAT NOT NULL, "count_candidates" INTEGER NOT NULL,
            "crop_sim_success" FLOAT, "crop_sim_failure" FLOAT, "crop_margin" FLOAT,
            "frame_sim_success" FLOAT, "frame_sim_failure" FLOAT, "frame_margin" FLOAT,
            "recency" INTEGER NOT NULL
        )""",
    "retrieval_scopes": """
        CREATE TABLE IF NOT EXISTS "retrieval_scopes" (
            "retrieval_id" BIGINT NOT NULL, "task" VARCHAR NOT NULL, "dataset" VARCHAR NOT NULL,
            "detector_key" VARCHAR NOT NULL, "clip_key" VARCHAR NOT NULL, "camera" VARCHAR,
            "computed_at" TIMESTAMP WITH TIME ZONE NOT NULL, PRIMARY KEY ("retrieval_id")
        )""",
    "retrieval_rows": """
        CREATE TABLE IF NOT EXISTS "retrieval_rows" (
            "retrieval_id" BIGINT NOT NULL, "episode_id" VARCHAR NOT NULL, "margin" FLOAT,
            "detected" BOOLEAN NOT NULL, "retrieved" BOOLEAN NOT NULL, "step_index" INTEGER, "rank" INTEGER,
            "score" FLOAT, "is_whole_image" BOOLEAN
        )""",
}


def _migrate_6_to_7(con, warehouse) -> None:
    """Format 7: frame_scores rows move under integer scopes (one per task, models, dataset and
    camera, numbered in key order, stamped with their rows' latest computed_at), each with its
    recency among its scope's frames of its episode (a row whose frame has no frame_keys row, which
    no view showed, goes); retrievals rows likewise under one scope per (task, dataset, models,
    camera) they name. The tables frame_scores and retrievals go (the views of those names replace
    them when the views are made)."""
    for table in ("frame_score_scopes", "frame_score_rows", "retrieval_scopes", "retrieval_rows"):
        con.execute(FORMAT_TABLES[7][table])
    con.execute(f"""
        INSERT INTO frame_score_scopes
        SELECT row_number() OVER (ORDER BY {_SCOPE_7}), {_SCOPE_7}, max("computed_at")
        FROM frame_scores GROUP BY {_SCOPE_7}
    """)
    con.execute(f"""
        INSERT INTO frame_score_rows
        SELECT scopes.scope_id, scores.frame_id, scores.rank, scores.logit, scores.count_candidates,
            scores.crop_sim_success, scores.crop_sim_failure, scores.crop_margin,
            scores.frame_sim_success, scores.frame_sim_failure, scores.frame_margin,
            row_number() OVER (PARTITION BY scopes.scope_id, keys.episode_id ORDER BY keys.step_index DESC) - 1
        FROM frame_scores AS scores
        JOIN frame_score_scopes AS scopes USING ({_SCOPE_7})
        JOIN frame_keys AS keys ON keys.frame_id = scores.frame_id
        ORDER BY scopes.scope_id, scores.frame_id
    """)
    con.execute("DROP TABLE frame_scores")
    con.execute(f"""
        INSERT INTO retrieval_scopes
        SELECT row_number() OVER (ORDER BY {_RETRIEVAL_SCOPE_7}), {_RETRIEVAL_SCOPE_7}, max("computed_at")
        FROM retrievals GROUP BY {_RETRIEVAL_SCOPE_7}
    """)
    con.execute("""
        INSERT INTO retrieval_rows
        SELECT scopes.retrieval_id, old.episode_id, old.margin, old.detected, old.retrieved, old.step_index,
            old.rank, old.score, old.is_whole_image
        FROM retrievals AS old
        JOIN retrieval_scopes AS scopes
            ON scopes.task = old.task AND scopes.dataset = old.dataset AND scopes.detector_key = old.detector_key
            AND scopes.clip_key = old.clip_key AND scopes.camera IS NOT DISTINCT FROM old.camera
        ORDER BY scopes.retrieval_id, old.episode_id
    """)
    con.execute("DROP TABLE retrievals")


MIGRATIONS = {
    1: _migrate_1_to_2,
    2: _migrate_2_to_3,
    3: _migrate_3_to_4,
    4: _migrate_4_to_5,
    5: _migrate_5_to_6,
    6: _migrate_6_to_7,
}  # from version N to N + 1
