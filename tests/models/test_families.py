"""zsbr.models.families: the one list of detector families, and what each says it does."""

from __future__ import annotations

import pytest

from zsbr.catalog import default_threshold
from zsbr.embed.runs import OBJECTNESS, Ranking
from zsbr.models import load_detector
from zsbr.models.families import DETECTORS, detector_of_key


@pytest.mark.parametrize("name", DETECTORS)
def test_a_detector_family_loads_its_classes_and_ranks_and_thresholds_as_it_says(tiny_models, name):
    family = DETECTORS[name]
    detector = load_detector(tiny_models[name])
    assert type(detector.model).__name__ == family.model_class
    assert hasattr(detector.model, "objectness_predictor") == family.ranks_by_objectness
    assert detector_of_key(detector.model_key) is family
    assert (Ranking.of(detector.model_key, ["a cup"]).name == OBJECTNESS) == family.ranks_by_objectness
    assert default_threshold(tiny_models[name]) == family.default_threshold
