"""The training selections by name (`zsbr train --selection`, an experiment row's `method`): the one
registry of them, as robomimic's `register_algo_factory_func`. The trainer asks it for the method
of a run and calls that; nothing branches on a method's name.

A method is a class built from the run's TrainConfig with four steps:

    prepare(warehouse, progress)  work before the run directory is written (Behavior Retrieval's VAE)
    restore(run)                  read back what `prepare` made, from a run being resumed
    select(warehouse) -> Selection  the episodes (and steps) the run trains on
    save(run)                     keep what `prepare` made in the run directory

Adding one is a class (zsbr.train.selection.EpisodeSelection for whole episodes,
zsbr.train.segments.SpanSelection for spans of steps) and a line below. The names are known without importing the classes: a method's module is imported when a
run uses it (Behavior Retrieval's brings torch; `zsbr train --help` need not).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from zsbr.errors import ZsbrError


@dataclass(frozen=True)
class Method:
    name: str
    implementation: str  # module:Class
    needs: str | None = None  # the TrainConfig field it requires and the methods not needing it leave unset
    unit: str | None = None  # the retrieval unit whose `segments` rows it trains on (segment | prefix)

    def load(self) -> type:
        module, _, name = self.implementation.partition(":")
        return getattr(importlib.import_module(module), name)


METHODS = {
    method.name: method
    for method in (
        Method("all", "zsbr.train.selection:AllEpisodes"),
        Method("success_only", "zsbr.train.selection:SuccessOnly"),
        Method("retrieved", "zsbr.train.selection:Retrieved", needs="task"),
        Method("behavior_retrieval", "zsbr.train.behavior_retrieval:BehaviorRetrieval", needs="task_data"),
        Method("segments", "zsbr.train.segments:RetrievedSegments", needs="task", unit="segment"),
        Method("prefixes", "zsbr.train.segments:RetrievedPrefixes", needs="task", unit="prefix"),
        Method("success_only_plus_segments", "zsbr.train.segments:SuccessOnlyPlusSegments"),
    )
}
NAMES = tuple(METHODS)


def method(name: str) -> Method:
    if name not in METHODS:
        raise ZsbrError(f"selection {name!r} is not one of {NAMES}")
    return METHODS[name]


def build(config):
    """The method of `config` (a TrainConfig), ready to prepare and select."""
    return method(config.selection).load()(config)
