"""The model families zsbr loads, named as their config.json's `model_type` (and the first part
of their model keys): the one list of them, with what differs between the detector families."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DetectorFamily:
    name: str
    model_class: str  # transformers' detection model class
    processor_class: str  # and its processor
    # OWLv2 ranks a frame's candidate boxes by its objectness head; OWL-ViT v1, which has none, by
    # the best logit over the ranking prompts
    ranks_by_objectness: bool
    default_threshold: float  # detection threshold of a task that sets none (the paper's; OWLv2's scores run lower)


DETECTORS = {
    family.name: family
    for family in (
        DetectorFamily("owlvit", "OwlViTForObjectDetection", "OwlViTProcessor", False, 0.1),
        DetectorFamily("owlv2", "Owlv2ForObjectDetection", "Owlv2Processor", True, 0.0),
    )
}
CLIPS = ("clip",)
FAMILIES = {"detector": tuple(DETECTORS), "clip": CLIPS}  # per kind of model


def detector_of_key(model_key: str) -> DetectorFamily:
    """The family of a detector's model_key (family:name:hash:dtype)."""
    return DETECTORS[model_key.partition(":")[0]]
