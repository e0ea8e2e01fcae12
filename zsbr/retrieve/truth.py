"""How a task's success curve, segments and sub-goal spans agree with per-step truth: boolean
steps columns such as the simulator's stages (`stage_in_bin`, recorded by `zsbr generate`), or
labels of the user's own ingested as steps columns. `zsbr retrieve ... --truth COLUMN[,COLUMN...]`.

Over a task's cached frames (task_frame_curves) joined with the truth at their steps:
- precision, recall and F1 of `holds` (success holds at the frame) against the truth;
- segment IoU: per episode, the frames inside the task's segments (task_segments, unit segment)
  against the frames where the truth holds, |both| / |either|, averaged over the episodes where
  either is not empty; and the same pooled over all frames;
- value-order correlation: the mean `trend` (Spearman of margin with time, task_episode_curves)
  over the episodes whose success label is true, as GVL reports it on successful demonstrations.
For a sub-goal sequence, with one truth column per sub-goal, in order:
- span accuracy: the fraction of frames whose aligned stage equals the truth's stage there (the
  number of sub-goals, in order, whose truth has held at or before that frame);
- progress accuracy: the fraction of episodes whose count of sub-goals reached (sequence_progress)
  equals the truth's at their last frame.
"""

from __future__ import annotations

from zsbr.errors import ZsbrError
from zsbr.retrieve.decisions import tiny_warning
from zsbr.storage.warehouse import check_identifier


def truth_columns(con, dataset: str, text: str, count: int, what: str) -> list[str]:
    """The comma-separated truth columns, `count` of them (one per sub-goal of `what`), each a
    boolean steps column with values in `dataset`."""
    columns = [c.strip() for c in text.split(",") if c.strip()]
    if len(columns) != count:
        raise ZsbrError(
            f"--truth {text!r}: {what} need(s) {count} boolean steps column(s), comma-separated, in order "
            f"(e.g. stage_in_bin), not {len(columns)}"
        )
    known = {name: kind for name, kind, *_ in con.execute("DESCRIBE steps").fetchall()}
    for column in columns:
        check_identifier(column, "--truth column")
        if known.get(column) != "BOOLEAN":
            stages = sorted(name for name, kind in known.items() if kind == "BOOLEAN" and name.startswith("stage_"))
            raise ZsbrError(
                f"--truth {column}: not a boolean steps column (the steps' stage columns: {', '.join(stages) or 'none'};"
                " `zsbr generate` records them, files generated before it did have none)"
            )
        labelled = con.execute(
            f'SELECT count("{column}") FROM steps WHERE dataset = $dataset', {"dataset": dataset}
        ).fetchall()[0][0]
        if not labelled:
            raise ZsbrError(f"--truth {column}: dataset {dataset!r} has no values in it (regenerate or re-ingest)")
    return columns


def _scope(con, task: str, dataset: str) -> dict:
    scopes = con.execute(
        "SELECT DISTINCT detector_key, clip_key, camera FROM task_frame_curves WHERE task = $task AND dataset = $dataset",
        {"task": task, "dataset": dataset},
    ).fetchall()
    if len(scopes) != 1:
        raise ZsbrError(
            f"task {task!r} on {dataset!r}: {'no scored frames: run `zsbr retrieve` first' if not scopes else 'several models or cameras scored: metrics need one'}"
        )
    return dict(zip(("detector_key", "clip_key", "camera"), scopes[0]), task=task, dataset=dataset)


def _is_tiny(con, keys: list[str]) -> bool:
    return con.execute(
        "SELECT coalesce(bool_or(is_tiny_random), false) FROM models WHERE list_contains($keys, model_key)",
        {"keys": keys},
    ).fetchall()[0][0]


def curve_metrics(con, task: str, dataset: str, column: str) -> dict:
    """The frame metrics of `task` on `dataset` against the steps column `column` (module doc)."""
    params = _scope(con, task, dataset)
    frames = f"""
        WITH frames AS (
            SELECT curves.episode_id, curves.holds, steps."{column}" AS truth,
                EXISTS (
                    SELECT 1 FROM task_segments AS s
                    WHERE s.task = curves.task AND s.dataset = curves.dataset AND s.episode_id = curves.episode_id
                        AND s.camera = curves.camera AND s.detector_key = curves.detector_key
                        AND s.clip_key = curves.clip_key AND s.unit = 'segment'
                        AND curves.step_index BETWEEN s.start_step AND s.end_step
                ) AS in_segment
            FROM task_frame_curves AS curves
            JOIN steps USING (dataset, episode_id, step_index)
            WHERE curves.task = $task AND curves.dataset = $dataset AND curves.detector_key = $detector_key
                AND curves.clip_key = $clip_key AND curves.camera = $camera AND steps."{column}" IS NOT NULL
        ),
        episodes AS (
            SELECT count(*) FILTER (WHERE in_segment AND truth) AS both_, count(*) FILTER (WHERE in_segment OR truth) AS either
            FROM frames GROUP BY episode_id
        )
        SELECT
            (SELECT count(*) FROM frames),
            (SELECT count(*) FILTER (WHERE holds AND truth) FROM frames),
            (SELECT count(*) FILTER (WHERE holds) FROM frames),
            (SELECT count(*) FILTER (WHERE truth) FROM frames),
            (SELECT avg(both_ / either) FILTER (WHERE either > 0) FROM episodes),
            (SELECT sum(both_) / nullif(sum(either), 0) FROM episodes)
    """
    count, true_positive, predicted, actual, iou, pooled_iou = con.execute(frames, params).fetchall()[0]
    precision = true_positive / predicted if predicted else None
    recall = true_positive / actual if actual else None
    f1 = 2 * precision * recall / (precision + recall) if precision and recall else None
    (voc, count_successes) = con.execute(
        """
        SELECT avg(curves.trend), count(curves.trend) FROM task_episode_curves AS curves
        JOIN episodes USING (dataset, episode_id)
        WHERE curves.task = $task AND curves.dataset = $dataset AND curves.detector_key = $detector_key
            AND curves.clip_key = $clip_key AND curves.camera = $camera AND episodes.success_label
        """,
        params,
    ).fetchall()[0]
    return {
        "truth": column,
        "is_tiny_random": _is_tiny(con, [params["detector_key"], params["clip_key"]]),
        "count_frames": count,
        "count_truth": actual,
        "count_holding": predicted,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "segment_iou": iou,
        "segment_iou_pooled": pooled_iou,
        "value_order_correlation": voc,
        "count_success_episodes": count_successes,
    }


def sequence_metrics(con, sequence, dataset: str, columns: list[str]) -> dict:
    """Span and progress accuracy of a sequence's (zsbr.retrieve.sequences.Sequence) written spans
    against one truth column per sub-goal, in order."""
    # the truth's stage: sub-goals whose truth has held by then, counted in order (a later one
    # counts only after every earlier one has)
    ordered = (
        "CASE "
        + " ".join(
            f"WHEN NOT ({' AND '.join(f'held_{k}' for k in range(j + 1))}) THEN {j}" for j in range(len(columns))
        )
        + f" ELSE {len(columns)} END"
    )
    held = ", ".join(
        f'bool_or(steps."{c}") OVER (PARTITION BY steps.episode_id ORDER BY steps.step_index '
        f"ROWS UNBOUNDED PRECEDING) AS held_{k}"
        for k, c in enumerate(columns)
    )
    query = f"""
        WITH truth AS (
            SELECT episode_id, step_index, {held}
            FROM steps WHERE dataset = $dataset
        ),
        staged AS (
            SELECT episode_id, step_index, {ordered} AS truth_stage,
                row_number() OVER (PARTITION BY episode_id ORDER BY step_index DESC) = 1 AS is_last
            FROM truth
        ),
        aligned AS (
            SELECT staged.episode_id, staged.step_index, staged.truth_stage,
                coalesce(max(spans.position) FILTER (WHERE staged.step_index >= spans.start_step), 0) AS stage
            FROM staged
            JOIN (SELECT DISTINCT episode_id FROM subgoal_spans WHERE sequence = $sequence AND dataset = $dataset)
                USING (episode_id)
            LEFT JOIN subgoal_spans AS spans
                ON spans.sequence = $sequence AND spans.dataset = $dataset AND spans.episode_id = staged.episode_id
                AND spans.start_step IS NOT NULL
            JOIN task_frame_curves AS curves
                ON curves.task = $first AND curves.dataset = $dataset AND curves.episode_id = staged.episode_id
                AND curves.step_index = staged.step_index
            GROUP BY ALL
        ),
        final AS (
            SELECT staged.episode_id, staged.truth_stage, progress.count_reached
            FROM staged
            JOIN sequence_progress AS progress
                ON progress.sequence = $sequence AND progress.dataset = $dataset
                AND progress.episode_id = staged.episode_id
            WHERE staged.is_last
        )
        SELECT
            (SELECT count(*) FROM aligned),
            (SELECT avg((stage = truth_stage)::INTEGER) FROM aligned),
            (SELECT count(*) FROM final),
            (SELECT avg((count_reached = truth_stage)::INTEGER) FROM final)
    """
    params = {"sequence": sequence.name, "dataset": dataset, "first": sequence.subgoals[0]}
    count_frames, span_accuracy, count_episodes, progress_accuracy = con.execute(query, params).fetchall()[0]
    keys = con.execute(
        "SELECT DISTINCT unnest([detector_key, clip_key]) FROM subgoal_spans WHERE sequence = $sequence "
        "AND dataset = $dataset",
        {"sequence": sequence.name, "dataset": dataset},
    ).fetchall()
    return {
        "truth": columns,
        "is_tiny_random": _is_tiny(con, [k for (k,) in keys]),
        "count_frames": count_frames,
        "span_accuracy": span_accuracy,
        "count_episodes": count_episodes,
        "progress_accuracy": progress_accuracy,
    }


def format_truth_metrics(metrics: dict) -> str:
    def pct(value):
        return "-" if value is None else f"{value:.1%}"

    def num(value):
        return "-" if value is None else f"{value:+.3f}"

    if "span_accuracy" in metrics:
        text = (
            f"against {', '.join(metrics['truth'])}: span accuracy {pct(metrics['span_accuracy'])} of "
            f"{metrics['count_frames']} frames, progress accuracy {pct(metrics['progress_accuracy'])} of "
            f"{metrics['count_episodes']} episodes"
        )
    else:
        text = (
            f"against {metrics['truth']} ({metrics['count_truth']} of {metrics['count_frames']} cached frames true): "
            f"frame precision {pct(metrics['precision'])}, recall {pct(metrics['recall'])}, F1 {pct(metrics['f1'])}; "
            f"segment IoU {pct(metrics['segment_iou'])} (pooled {pct(metrics['segment_iou_pooled'])}); "
            f"value-order correlation {num(metrics['value_order_correlation'])} over "
            f"{metrics['count_success_episodes']} successful episodes"
        )
    return text + (f" ({tiny_warning('scored', 'these figures are')})" if metrics["is_tiny_random"] else "")
