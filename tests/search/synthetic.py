"""A synthetic embedding cache, clustered like real robot data (the frames of an episode lie close
together), written through the real cache writer into a real warehouse, with its numpy arrays kept
for the reference answers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from zsbr.storage import cache, db
from zsbr.storage.warehouse import Warehouse

DETECTOR, CLIP = "owlvit:synthetic:detector:fp32", "clip:synthetic:clip:fp32"
COMMIT_EPISODES = 50
MODELS = {"detector": ("synthetic-detector", DETECTOR), "clip": ("synthetic-clip", CLIP)}


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def list_array(x: np.ndarray) -> pa.Array:
    return pa.ListArray.from_arrays(pa.array(np.arange(0, x.size + 1, x.shape[1], dtype=np.int32)), pa.array(x.ravel()))


@dataclass
class Cache:
    """What was written: one entry per frame, in frame order."""

    dim: int
    boxes: int
    episode: list = field(default_factory=list)
    step: list = field(default_factory=list)
    whole: list = field(default_factory=list)  # [dim] per frame
    crops: list = field(default_factory=list)  # [boxes, dim] per frame
    classes: list = field(default_factory=list)  # [boxes, dim] per frame
    shift: list = field(default_factory=list)  # [boxes] per frame
    scale: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(getattr(self, name)) for name in ("whole", "crops", "classes", "shift", "scale")}


def write(
    warehouse: Warehouse,
    episodes: int,
    steps: int,
    dim: int = 32,
    boxes: int = 4,
    seed: int = 0,
    dataset: str = "d",
    first_episode: int = 0,
    into: Cache | None = None,
    clip_key: str = CLIP,
    episode_name: str = "ep{:05d}",
) -> Cache:
    """`episodes` episodes of `steps` frames each (committed COMMIT_EPISODES at a time)."""
    rng = np.random.default_rng([seed, first_episode])
    written = into or Cache(dim, boxes)
    centers = unit(rng.standard_normal((8, dim)))  # scenes the episodes are drawn from
    pending = []
    for e in range(first_episode, first_episode + episodes):
        center = centers[rng.integers(len(centers))] + 0.3 * unit(rng.standard_normal(dim))
        whole = unit(center + 0.15 * rng.standard_normal((steps, dim)))
        crops = unit(center + 0.25 * rng.standard_normal((steps, boxes, dim)))
        classes = unit(rng.standard_normal((steps, boxes, dim)) + center)
        shift = rng.normal(-2, 1, (steps, boxes)).astype(np.float32)
        scale = rng.uniform(0.5, 2, (steps, boxes)).astype(np.float32)
        key = {
            "dataset": [dataset] * steps,
            "episode_id": [episode_name.format(e)] * steps,
            "step_index": pa.array(np.arange(steps), pa.int32()),
            "camera": ["cam"] * steps,
        }
        per_box = {
            k: pa.array(np.repeat(np.asarray(v.to_pylist() if isinstance(v, pa.Array) else v), boxes))
            for k, v in key.items()
        }
        per_box["step_index"] = per_box["step_index"].cast(pa.int32())
        ranks = pa.array(np.tile(np.arange(boxes), steps), pa.int32())
        n = steps * boxes
        tables = {
            "boxes": pa.table(
                {
                    **per_box,
                    "detector_key": [DETECTOR] * n,
                    "rank": ranks,
                    "patch_index": ranks,
                    "box_cxcywh": list_array(np.full((n, 4), 0.5, np.float32)),
                    "box_xyxy": list_array(np.tile(np.float32([[1, 2, 10, 12]]), (n, 1)) + np.arange(n)[:, None]),
                    "objectness": pa.nulls(n, pa.float32()),
                    "logit_shift": shift.ravel(),
                    "logit_scale": scale.ravel(),
                    "class_embed": list_array(classes.reshape(n, dim)),
                }
            ),
            "crops": pa.table(
                {
                    **per_box,
                    "detector_key": [DETECTOR] * n,
                    "rank": ranks,
                    "clip_key": [clip_key] * n,
                    "crop_xyxy": list_array(np.tile(np.int32([[0, 0, 16, 16]]), (n, 1))),
                    "image_embed": list_array(crops.reshape(n, dim)),
                }
            ),
            "frame_embeds": pa.table({**key, "clip_key": [clip_key] * steps, "image_embed": list_array(whole)}),
        }
        pending.append(tables)
        if len(pending) == COMMIT_EPISODES or e == first_episode + episodes - 1:
            _commit(warehouse, pending)
            pending = []
        written.episode += [episode_name.format(e)] * steps
        written.step += list(range(steps))
        written.whole += list(whole)
        written.crops += list(crops)
        written.classes += list(classes)
        written.shift += list(shift)
        written.scale += list(scale)
    return written


def _commit(warehouse: Warehouse, pending: list[dict]) -> None:
    with db.write(warehouse) as con, db.transaction(con):
        for name in pending[0]:
            cache.insert_rows(con, warehouse.root, name, pa.concat_tables([t[name] for t in pending]), "fp32")


def query(seed: int, dim: int) -> np.ndarray:
    """A text-like query: near a scene, far from every single frame."""
    return unit(np.random.default_rng(seed).standard_normal(dim))
