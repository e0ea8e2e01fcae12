"""The cached parts reproduce the models exactly (float rounding only).

Detection: logits recomputed from the text-free candidates and the query embeddings equal
`model(input_ids=..., pixel_values=...).logits`; boxes mapped to frame pixels equal the
processor's own post-processing (which knows about OWLv2's padding to a square).
CLIP: the embeddings equal CLIPModel's normalised image_embeds / text_embeds.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from zsbr.models import load_clip, load_detector

RNG = np.random.default_rng(7)


def random_prompts(n: int) -> list[str]:
    letters = list("abcdefghijklmnopqrstuvwxyz ")
    return ["".join(RNG.choice(letters, size=RNG.integers(3, 30))).strip() or "x" for _ in range(n)]


def random_images(sizes) -> list[Image.Image]:
    return [Image.fromarray(RNG.integers(0, 256, size=(h, w, 3), dtype=np.uint8)) for h, w in sizes]


SIZES = [(84, 120), (120, 84), (64, 64)]  # (height, width): wide, tall, square


@pytest.mark.parametrize("family", ["owlvit", "owlv2"])
def test_detection_logits_from_cached_parts_equal_the_models(tiny_models, family):
    detector = load_detector(tiny_models[family])
    prompts = random_prompts(5)
    images = random_images(SIZES)
    pixel_values = detector.pixel_values(images)
    candidates = detector.candidates(pixel_values)
    text = detector.text_inputs(prompts)
    with torch.inference_mode():
        out = detector.model(
            input_ids=text["input_ids"].repeat(len(images), 1),
            attention_mask=text["attention_mask"].repeat(len(images), 1),
            pixel_values=pixel_values,
        )
    expected = out.logits.numpy()
    recomputed = candidates.logits(detector.embed_queries(prompts))
    assert recomputed.shape == expected.shape == (len(images), detector.num_patches, len(prompts))
    scale = np.abs(expected).max()
    np.testing.assert_allclose(recomputed, expected, rtol=0, atol=1e-6 * scale)
    np.testing.assert_array_equal(candidates.boxes_cxcywh, out.pred_boxes.numpy())
    if family == "owlv2":
        np.testing.assert_array_equal(candidates.objectness, out.objectness_logits.numpy())
    else:
        assert candidates.objectness is None

    # Frame-pixel boxes: the processor's post-processing, clipped to the frame.
    processed = detector.processor.image_processor.post_process_object_detection(
        out, threshold=-np.inf, target_sizes=[(h, w) for h, w in SIZES]
    )
    for i, (h, w) in enumerate(SIZES):
        theirs = processed[i]["boxes"].numpy().clip(0, [w, h, w, h])
        np.testing.assert_allclose(detector.frame_boxes(candidates.boxes_cxcywh[i], w, h), theirs, atol=1e-4)


def test_owlv2_pads_to_a_square_and_owlvit_stretches(tiny_models):
    v1, v2 = load_detector(tiny_models["owlvit"]), load_detector(tiny_models["owlv2"])
    assert not v1.pads_to_square and v2.pads_to_square
    box = np.array([0.5, 0.5, 1.0, 1.0], dtype=np.float32)  # the whole unit square
    np.testing.assert_allclose(v1.frame_boxes(box, 120, 84), [0, 0, 120, 84])
    # OWLv2's unit square is 120 x 120 (frame padded at the bottom): clipped back to the frame.
    np.testing.assert_allclose(v2.frame_boxes(np.array([0.25, 0.25, 0.5, 0.5], np.float32), 120, 84), [0, 0, 60, 60])


def test_clip_embeddings_equal_the_models(tiny_models):
    clip = load_clip(tiny_models["clip"])
    prompts, images = random_prompts(3), random_images(SIZES)
    inputs = clip.processor(text=prompts, images=images, return_tensors="pt", padding=True)
    with torch.inference_mode():
        out = clip.model(**inputs)
    np.testing.assert_allclose(clip.embed_texts(prompts), out.text_embeds.numpy(), atol=1e-6)
    np.testing.assert_allclose(clip.embed_images(images), out.image_embeds.numpy(), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(clip.embed_images(images), axis=1), 1.0, atol=1e-6)
