"""Embed test fixtures: forward counting, warehouses by name (`ingested` and `tiny_config` are shared)."""

from __future__ import annotations

from collections import Counter

import pytest

from zsbr.embed.job import build_models


class ForwardCounter:
    """A model builder for run_embed that counts every module forward of the models it builds."""

    def __init__(self):
        self.calls = Counter()
        self.builds = []

    def __call__(self, config, need_detector):
        detector, clip = build_models(config, need_detector)
        self.builds.append(need_detector)
        for name, loaded in (("detector", detector), ("clip", clip)):
            if loaded is not None:
                for module in loaded.model.modules():
                    module.register_forward_hook(lambda *_, name=name: self.calls.update([name]))
        return detector, clip


@pytest.fixture
def counter():
    return ForwardCounter()


@pytest.fixture
def warehouse_factory(tmp_path):
    from zsbr.storage.warehouse import Warehouse

    return lambda name: Warehouse(tmp_path / name)
