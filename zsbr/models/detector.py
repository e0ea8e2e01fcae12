"""OWL-ViT v1 / OWLv2 split into a text-free image side (cached per frame) and a text side.

OWL scores query q against patch p as `(ĉ_p · q̂ + shift_p) * scale_p`. `candidates` returns
ĉ, shift, scale, the box and (OWLv2) objectness of every patch; `embed_queries` returns q̂. Both
normalise exactly as transformers' class head does (the query twice: once in the OWL model,
once in the head, with its +1e-6), so the logits recomputed from them equal the model's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zsbr.errors import ZsbrError
from zsbr.models.base import LoadedModel, from_pretrained
from zsbr.models.families import DETECTORS
from zsbr.models.identity import ModelRef


@dataclass
class Candidates:
    """Every patch of a batch of frames, text-free. Arrays are float32, first axis = frame."""

    class_embed: np.ndarray  # [B, P, D], normalised as the class head does
    logit_shift: np.ndarray  # [B, P]
    logit_scale: np.ndarray  # [B, P], elu(raw) + 1
    boxes_cxcywh: np.ndarray  # [B, P, 4], normalised to the (padded, square) model input
    objectness: np.ndarray | None  # [B, P] logits (OWLv2), None for OWL-ViT v1

    def logits(self, queries: np.ndarray) -> np.ndarray:
        """[B, P, Q] detection logits for normalised queries [Q, D], as the model computes them."""
        return (self.class_embed @ queries.T + self.logit_shift[..., None]) * self.logit_scale[..., None]


class Detector(LoadedModel):
    """An OWL-ViT v1 or OWLv2 detector; `model_key` names every row made from its outputs."""

    kind = "detector"

    def __init__(self, model: str | ModelRef, dtype: str = "fp32", device: str = "cpu"):
        import transformers as tf

        super().__init__(model, dtype, device)
        family = DETECTORS[self.family]
        self.ranks_by_objectness = family.ranks_by_objectness
        model_class, processor_class = getattr(tf, family.model_class), getattr(tf, family.processor_class)
        self.model, self.processor = from_pretrained(model_class, processor_class, self.files, dtype, device)
        # OWLv2 pads frames to a square (bottom/right) before resizing; OWL-ViT v1 stretches them.
        self.pads_to_square = bool(getattr(self.processor.image_processor, "do_pad", False))
        self._ranking: tuple[tuple[str, ...], np.ndarray] | None = None

    @property
    def embed_dim(self) -> int:
        return int(self.model.class_head.dense0.out_features)

    @property
    def image_size(self) -> int:
        return int(self.model.config.vision_config.image_size)

    @property
    def num_patches(self) -> int:
        return int(self.model.num_patches_height * self.model.num_patches_width)

    def text_inputs(self, texts: list[str]) -> dict:
        """Token ids as the OWL processor makes them (padded to the tokenizer's max length)."""
        if not texts:
            raise ZsbrError("no detection prompts given")
        encoded = self.processor(text=list(texts), return_tensors="pt", truncation=True)
        return {k: encoded[k].to(self.device) for k in ("input_ids", "attention_mask")}

    def embed_queries(self, texts: list[str]) -> np.ndarray:
        """[len(texts), embed_dim] float32 query embeddings, normalised twice as OWL scores them."""
        import torch

        with torch.inference_mode():
            projected = getattr(self.model, self.family).get_text_features(**self.text_inputs(texts)).pooler_output
            once = projected / torch.linalg.norm(projected, ord=2, dim=-1, keepdim=True)
            twice = once / (torch.linalg.norm(once, dim=-1, keepdim=True) + 1e-6)
        return twice.float().cpu().numpy()

    def candidates(self, pixel_values) -> Candidates:
        """The text-free outputs of every patch for a batch of processed frames."""
        import torch

        model = self.model
        with torch.inference_mode():
            feature_map = model.image_embedder(pixel_values=pixel_values)[0]
            batch, height, width, hidden = feature_map.shape
            feats = feature_map.reshape(batch, height * width, hidden)
            raw = model.class_head.dense0(feats)
            class_embed = raw / (torch.linalg.norm(raw, dim=-1, keepdim=True) + 1e-6)
            shift = model.class_head.logit_shift(feats)[..., 0]
            scale = model.class_head.elu(model.class_head.logit_scale(feats))[..., 0] + 1
            boxes = model.box_predictor(feats, feature_map)
            objectness = model.objectness_predictor(feats) if self.ranks_by_objectness else None

        def numpy(t):
            return t.float().cpu().numpy()

        return Candidates(
            class_embed=numpy(class_embed),
            logit_shift=numpy(shift),
            logit_scale=numpy(scale),
            boxes_cxcywh=numpy(boxes),
            objectness=None if objectness is None else numpy(objectness),
        )

    def ranking_scores(self, candidates: Candidates, prompts: list[str]) -> np.ndarray:
        """[B, P] what candidates are ranked by: OWLv2 objectness, OWL-ViT v1 the best logit over
        `prompts` (embedded on first use, so a run with nothing to detect runs no text pass)."""
        if candidates.objectness is not None:
            return candidates.objectness
        if self._ranking is None or self._ranking[0] != tuple(prompts):
            self._ranking = (tuple(prompts), self.embed_queries(list(prompts)))
        return candidates.logits(self._ranking[1]).max(axis=-1)

    def frame_boxes(self, boxes_cxcywh: np.ndarray, width: int, height: int) -> np.ndarray:
        """[..., 4] normalised cxcywh -> frame-pixel xyxy, clipped to the frame.

        The model's unit square is the padded square (side = the longer edge) for OWLv2 and the
        stretched frame for OWL-ViT v1.
        """
        cx, cy, w, h = np.moveaxis(boxes_cxcywh.astype(np.float32), -1, 0)
        sx, sy = (max(width, height),) * 2 if self.pads_to_square else (width, height)
        xyxy = np.stack([(cx - w / 2) * sx, (cy - h / 2) * sy, (cx + w / 2) * sx, (cy + h / 2) * sy], axis=-1)
        return np.clip(xyxy, 0, np.array([width, height, width, height], dtype=np.float32)).astype(np.float32)
