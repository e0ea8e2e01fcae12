"""zsbr.train.methods: the one registry of training selections, which the trainer, the train CLI
and the experiment file read."""

from __future__ import annotations

import pytest

from zsbr.cli import build_parser
from zsbr.errors import ZsbrError
from zsbr.train import methods
from zsbr.train.config import TrainConfig


@pytest.mark.parametrize("name", methods.NAMES)
def test_every_method_loads_with_the_steps_the_trainer_calls(name):
    implementation = methods.method(name).load()
    for step in ("prepare", "restore", "select", "save"):
        assert callable(getattr(implementation, step)), (name, step)
    needs = methods.METHODS[name].needs
    config = TrainConfig("prior", name, **({needs: "other"} if needs else {}))
    assert isinstance(methods.build(config), implementation)


def test_what_one_method_needs_the_others_refuse():
    with pytest.raises(ZsbrError, match="--selection retrieved needs --task"):
        TrainConfig("prior", "retrieved")
    with pytest.raises(ZsbrError, match="--task-data applies to --selection behavior_retrieval only, not all"):
        TrainConfig("prior", "all", task_data="demos")
    with pytest.raises(ZsbrError, match="selection 'everything' is not one of"):
        methods.method("everything")


def test_the_train_cli_offers_the_registered_names():
    train = build_parser()._subparsers._group_actions[0].choices["train"]
    selection = next(a for a in train._actions if a.dest == "selection")
    assert tuple(selection.choices) == methods.NAMES
