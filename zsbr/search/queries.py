"""A search's query vector: a text through the cached models' text encoders, or a cached frame.

Texts are embedded once per (model_key, text) into `prompts`, as task prompts are: a repeated
search loads no model. A text not embedded yet loads the text side of the model the cache was
made with (its recorded name or directory), checked to give the cached model key, so a query is
never compared with vectors of another model.
"""

from __future__ import annotations

import numpy as np

from zsbr.errors import ZsbrError
from zsbr.storage import db, vectors
from zsbr.storage.warehouse import Warehouse


def _cached_text(warehouse: Warehouse, model_key: str, text: str) -> np.ndarray | None:
    with db.read(warehouse) as con:
        rows = con.execute(
            "SELECT text_embed FROM prompts WHERE model_key = ? AND text = ?", [model_key, text]
        ).fetchall()
    return np.asarray(rows[0][0], np.float32) if rows else None


def _loaded(name_or_path: str, kind: str, model_key: str, device: str):
    from zsbr.models import load_clip, load_detector, resolve_model

    ref = resolve_model(name_or_path, kind)
    dtypes = [dtype for dtype, key in ref.keys().items() if key == model_key]
    if not dtypes:
        raise ZsbrError(
            f"the {kind} at {name_or_path} is not the one the cache was embedded with ({model_key}): "
            "its files changed; pass --detector/--clip naming the model the cache was built with"
        )
    return (load_clip if kind == "clip" else load_detector)(ref, dtypes[0], device)


def text_embedding(
    warehouse: Warehouse, text: str, kind: str, name_or_path: str, model_key: str, device: str = "cpu"
) -> np.ndarray:
    """`text` as the `kind` model (detector: its query encoder; clip: its text encoder) of
    `model_key` embeds it, from `prompts` or computed once into it."""
    from zsbr.retrieve.prompts import embed_prompts

    found = _cached_text(warehouse, model_key, text)
    if found is not None:
        return found
    model = _loaded(name_or_path, kind, model_key, device)
    encode = model.embed_texts if kind == "clip" else model.embed_queries
    with db.write(warehouse) as con:
        embed_prompts(con, model_key, [text], encode)
    return _cached_text(warehouse, model_key, text)


def parse_frame(spec: str) -> tuple[str, int, str | None]:
    """EPISODE:STEP[:CAMERA] (an episode id may itself hold ':'; the step is the last integer)."""
    parts = spec.split(":")
    for at in (len(parts) - 1, len(parts) - 2):
        if at >= 1 and parts[at].lstrip("-").isdigit():
            camera = ":".join(parts[at + 1 :]) or None
            return ":".join(parts[:at]), int(parts[at]), camera
    raise ZsbrError(f"--like {spec!r}: expected EPISODE:STEP or EPISODE:STEP:CAMERA")


def frame_embedding(con, dataset: str, spec: str, clip_key: str, camera: str | None) -> tuple[np.ndarray, int, str]:
    """The cached whole-frame embedding of EPISODE:STEP[:CAMERA], with its frame_id and camera."""
    episode, step, given = parse_frame(spec)
    camera = given or camera
    rows = con.execute(
        "SELECT frame_id, camera, vector_id FROM frame_embeds WHERE dataset = $dataset AND episode_id = $episode "
        "AND step_index = $step AND clip_key = $clip AND ($camera IS NULL OR camera = $camera) ORDER BY camera",
        {"dataset": dataset, "episode": episode, "step": step, "clip": clip_key, "camera": camera},
    ).fetchall()
    if not rows:
        raise ZsbrError(
            f"--like {spec}: dataset {dataset!r} has no cached frame embedding of episode {episode!r} step {step}"
            + (f" camera {camera!r}" if camera else "")
            + ' (is it embedded? `zsbr sql "SELECT * FROM frame_embeds ..."`)'
        )
    if len(rows) > 1:
        raise ZsbrError(f"--like {spec}: that step is cached for cameras {[r[1] for r in rows]}: add :CAMERA")
    frame_id, camera, vector_id = rows[0]
    vector = vectors.read(con, vectors.root_of(con), "frame_embeds", clip_key, [vector_id])[0]
    return vector, frame_id, camera
