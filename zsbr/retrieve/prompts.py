"""Text embeddings of task prompts, computed once per (model_key, text) into `prompts`.

Only the text encoders run: a new task costs a few text passes, never an image model. The
ensembling of several prompts per role happens in SQL (sql/cache/task_prompt_embeds.sql).
"""

from __future__ import annotations

import contextlib
from datetime import UTC, datetime

from zsbr.storage.db import insert, transaction


def embed_prompts(con, model_key: str, texts: list[str], encode) -> int:
    """Embed the texts not yet in `prompts` under model_key with `encode(texts) -> [n, D]`.

    Returns how many were embedded (0 on a second call: nothing runs).
    """
    texts = list(dict.fromkeys(texts))
    known = {
        row[0]
        for row in con.execute(
            "SELECT text FROM prompts WHERE model_key = $key AND list_contains($texts, text)",
            {"key": model_key, "texts": texts},
        ).fetchall()
    }
    missing = [t for t in texts if t not in known]
    if not missing:
        return 0
    with _one_thread():
        vectors = encode(missing)
    now = datetime.now(UTC)
    rows = [
        {"model_key": model_key, "text": text, "text_embed": vector.tolist(), "created_at": now}
        for text, vector in zip(missing, vectors)
    ]
    with transaction(con):
        insert(con, "prompts", rows, "ON CONFLICT DO NOTHING")
    return len(rows)


@contextlib.contextmanager
def _one_thread():
    """Run torch on one thread for a few prompts: measured on the shared 2-core machine, the
    three prompts of a task took 0.4 s on one thread and 1-5 s on two (threads spinning
    against each other's load, for matrices too small to split)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def embed_task_prompts(con, task, detector, clip) -> int:
    """Register the two models and embed the task's prompts: detect with the detector's query
    encoder, success and failure with CLIP's text encoder. Returns the number embedded."""
    from zsbr.models import register

    register(con, detector, clip)
    count = embed_prompts(con, detector.model_key, list(task.detect_prompts), detector.embed_queries)
    count += embed_prompts(con, clip.model_key, [*task.success_prompts, *task.failure_prompts], clip.embed_texts)
    return count
