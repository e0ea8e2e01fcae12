"""The three kinds of cached vector a search ranks, and how each is scored exactly.

- frame: a whole frame's CLIP image embedding (frame_embeds), scored by cosine with a CLIP text
  embedding or another frame's embedding;
- crop: a candidate box's crop, CLIP (crops), likewise;
- box: a candidate box's OWL class embedding (boxes), scored by the detector's own logit for a
  text query, (class_embed . q + logit_shift) * logit_scale: the number the retrieval views use.

An index holds inner products only, so a box is indexed as [scale * class_embed, scale * shift]
and queried with [q, 1]: their inner product is the logit itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zsbr.storage.vectors import MODEL_COLUMN


@dataclass(frozen=True)
class Kind:
    name: str
    table: str
    scalars: tuple[str, ...] = ()  # row columns its exact score needs beside the vector

    @property
    def model_column(self) -> str:
        return MODEL_COLUMN[self.table]

    def index_dim(self, dim: int) -> int:
        return dim + len(self.scalars) // 2

    def scores(self, dots: np.ndarray, scalars: dict[str, np.ndarray]) -> np.ndarray:
        """Exact scores from the vectors' dot products with the query and their rows' scalars."""
        if self.name == "box":
            return (dots + scalars["logit_shift"]) * scalars["logit_scale"]
        return dots

    def index_vectors(self, vectors: np.ndarray, scalars: dict[str, np.ndarray]) -> np.ndarray:
        """What the index stores for these rows: inner products with `index_query` are their scores."""
        if self.name == "box":
            scale = scalars["logit_scale"][:, None]
            return np.hstack([vectors * scale, scalars["logit_shift"][:, None] * scale]).astype(np.float32)
        return np.asarray(vectors, np.float32)

    def index_query(self, query: np.ndarray) -> np.ndarray:
        return np.append(query, np.float32(1)).astype(np.float32) if self.name == "box" else query.astype(np.float32)


KINDS = {
    "frame": Kind("frame", "frame_embeds"),
    "crop": Kind("crop", "crops"),
    "box": Kind("box", "boxes", ("logit_shift", "logit_scale")),
}
KIND_OF_TABLE = {kind.table: kind for kind in KINDS.values()}
