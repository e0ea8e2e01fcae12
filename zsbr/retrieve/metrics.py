"""Quality of a written retrieval against the ground truth (view task_retrieval_metrics)."""

from __future__ import annotations


def retrieval_metrics(con, task: str, dataset: str) -> dict | None:
    """The task_retrieval_metrics row of (task, dataset), or None before `zsbr retrieve`."""
    relation = con.execute(
        "SELECT * FROM task_retrieval_metrics WHERE task = $task AND dataset = $dataset",
        {"task": task, "dataset": dataset},
    )
    rows = relation.fetchall()
    return None if not rows else dict(zip([d[0] for d in relation.description], rows[0]))


def _ratio(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def format_metrics(metrics: dict) -> str:
    if not metrics["count_labelled"]:
        return f"metrics: none of the {metrics['count_episodes']} episodes has a ground-truth success label"
    m = metrics
    return "\n".join(
        [
            f"metrics over {m['count_labelled']} labelled episodes ({m['count_successes']} successes), "
            f"{m['count_retrieved']} retrieved:",
            f"  accuracy {_ratio(m['accuracy'])}  precision {_ratio(m['precision'])}  "
            f"recall {_ratio(m['recall'])}  F1 {_ratio(m['f1'])}",
            f"  TP {m['count_true_positives']}  FP {m['count_false_positives']}  "
            f"FN {m['count_false_negatives']}  TN {m['count_true_negatives']}",
        ]
    )
