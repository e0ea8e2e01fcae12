"""Which episodes a run trains on: all, the ground-truth successes, or what a retrieval chose (the
training methods of zsbr.train.methods that choose whole episodes).

Episodes are read from the dataset's episodes.parquet files; retrieval decisions from the
`retrievals` table in zsbr.duckdb (opened read-only). The trainer sees only the result.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.dataset as pads

from zsbr.errors import ZsbrError
from zsbr.retrieve.decisions import TINY_WARNING, read_decisions
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse
from zsbr.train import methods


@dataclass
class Selection:
    dataset: str
    selection: str
    task: str | None
    episode_ids: list[str]  # sorted
    num_steps: dict[str, int]  # of the selected episodes
    env_metas: list[str] = field(
        default_factory=list
    )  # distinct env_meta JSON of the selected episodes, most common first
    dataset_episodes: int = 0
    labelled_successes: int = 0  # among the selected episodes
    # accuracy, precision, recall against success_label where labelled; the models that decided
    retrieval: dict | None = None
    # behavior_retrieval: the retrieved steps of each selected episode (sequences start only there;
    # None: at every step), the task demos trained on beside them, and what the retrieval found
    starts: dict[str, list[int]] | None = None
    task_part: Selection | None = None
    behavior_retrieval: dict | None = None
    # segments, prefixes, success_only_plus_segments: the (first, last) steps of each selected
    # episode that sequences start in and never read past (zsbr.train.sequences), and what they are
    spans: dict[str, list[tuple[int, int]]] | None = None
    segments: dict | None = None

    @property
    def total_steps(self) -> int:
        """Sequence starts: every step of the selected episodes, their `starts`, or their spans' steps."""
        if self.spans is not None:
            return sum(e - s + 1 for spans in self.spans.values() for s, e in spans)
        if self.starts is None:
            return sum(self.num_steps.values())
        return sum(len(s) for s in self.starts.values())

    def to_dict(self) -> dict:
        out = {
            "dataset": self.dataset,
            "selection": self.selection,
            "task": self.task,
            "count_episodes": len(self.episode_ids),
            "count_steps": self.total_steps,
            "count_dataset_episodes": self.dataset_episodes,
            "count_labelled_successes": self.labelled_successes,
            "retrieval": self.retrieval,
        }
        if self.task_part is not None:
            out["task_data"] = self.task_part.to_dict()
            out["behavior_retrieval"] = self.behavior_retrieval
        if self.spans is not None:
            out["segments"] = self.segments
            out["spans"] = {e: [[s, t] for s, t in spans] for e, spans in sorted(self.spans.items())}
        return {**out, "env_metas": self.env_metas, "episode_ids": self.episode_ids}

    def __str__(self) -> str:
        text = (
            f"{self.selection}: {len(self.episode_ids)} of {self.dataset_episodes} episodes of {self.dataset!r} "
            f"({self.total_steps} steps, {self.labelled_successes} labelled successes)"
        )
        if self.retrieval and self.retrieval["accuracy"] is not None:
            text += (
                f", retrieval accuracy {self.retrieval['accuracy']:.1%} on {self.retrieval['count_labelled']} labelled"
            )
        if self.retrieval and self.retrieval["is_tiny_random"]:
            text += f" ({TINY_WARNING})"
        if self.segments:
            text += f", in {self.segments['count_spans']} {self.segments['what']}"
        if self.behavior_retrieval:
            found = self.behavior_retrieval
            text += (
                f", {found['fraction_retrieved']:.1%} of {found['count_prior_pairs']} prior pairs retrieved"
                f", with {self.task_part.total_steps} steps of task data {self.task_part.dataset!r}"
            )
        return text


def dataset_episodes(warehouse: Warehouse, dataset: str) -> list[dict]:
    """Every episode of `dataset`: episode_id, num_steps, success_label, env_meta, task."""
    files = [str(f) for f in warehouse.source_files("episodes", dataset)]
    if not files:
        known = sorted({d.parent.name for d in warehouse.source_dirs()})
        raise ZsbrError(f"dataset {dataset!r} is not in warehouse {warehouse.root} (datasets: {known or 'none'})")
    table = pads.dataset(files, format="parquet").to_table(
        columns=["episode_id", "num_steps", "success_label", "env_meta", "task"],
        filter=pads.field("dataset") == dataset,
    )
    return table.to_pylist()


def retrieval_decisions(warehouse: Warehouse, task: str, dataset: str) -> tuple[dict[str, bool], dict]:
    """episode_id -> retrieved, and the models that decided (detector_key, clip_key, is_tiny_random)."""
    with db.read(warehouse) as con:
        decisions = read_decisions(con, task, dataset)
    return decisions.retrieved(), decisions.models()


def select(warehouse: Warehouse, dataset: str, selection: str, task: str | None = None) -> Selection:
    """The episodes of `dataset` that the whole-episode method `selection` (an EpisodeSelection of
    zsbr.train.methods: all, success_only, retrieved) chooses."""
    chooser = methods.method(selection).load()
    if not issubclass(chooser, EpisodeSelection):
        raise ZsbrError(f"selection {selection!r} does not choose whole episodes")
    episodes = {row["episode_id"]: row for row in dataset_episodes(warehouse, dataset)}
    chosen, retrieval = chooser.choose(warehouse, dataset, episodes, task)
    return of_episodes(dataset, selection, episodes, chosen, task, retrieval)


class ChosenSelection:
    """A training method whose `select` alone decides what the run trains on: nothing to prepare
    before the run or to keep beside it (see zsbr.train.methods)."""

    def __init__(self, config):
        self.config = config

    def prepare(self, warehouse: Warehouse, progress: bool) -> None:
        """Nothing to do before the run directory is written."""

    def restore(self, run: Path) -> None:
        """Nothing to read back from a resumed run: the selection is made again (and checked)."""

    def save(self, run: Path) -> None:
        """Nothing to keep beside the run but its selection.json."""

    def select(self, warehouse: Warehouse) -> Selection:
        raise NotImplementedError


class EpisodeSelection(ChosenSelection):
    """A training method that trains on whole episodes of the run's dataset, which `choose` picks."""

    def select(self, warehouse: Warehouse) -> Selection:
        return select(warehouse, self.config.dataset, self.config.selection, self.config.task)

    @staticmethod
    def choose(
        warehouse: Warehouse, dataset: str, episodes: dict[str, dict], task: str | None
    ) -> tuple[list, dict | None]:
        """The chosen episode ids among `episodes` (episode_id -> its row), and what decided them."""
        raise NotImplementedError


class AllEpisodes(EpisodeSelection):
    """Every episode of the dataset."""

    @staticmethod
    def choose(warehouse, dataset, episodes, task):
        return list(episodes), None


class SuccessOnly(EpisodeSelection):
    """The episodes labelled successful (the oracle baseline)."""

    @staticmethod
    def choose(warehouse, dataset, episodes, task):
        unlabelled = [e for e, row in episodes.items() if row["success_label"] is None]
        if len(unlabelled) == len(episodes):
            raise ZsbrError(f"dataset {dataset!r} has no success labels: --selection success_only needs them")
        return [e for e, row in episodes.items() if row["success_label"]], None


class Retrieved(EpisodeSelection):
    """The episodes a retrieval task chose (the `retrievals` table), with its accuracy where labelled."""

    @staticmethod
    def choose(warehouse, dataset, episodes, task):
        decisions, models = retrieval_decisions(warehouse, task, dataset)
        unknown = sorted(set(decisions) - set(episodes))
        if unknown:
            raise ZsbrError(
                f"retrievals for task {task!r} name {len(unknown)} episode(s) not in dataset {dataset!r} "
                f"(e.g. {unknown[0]!r}): the retrieval is stale, rerun it"
            )
        chosen = [e for e, retrieved in decisions.items() if retrieved]
        return chosen, {**retrieval_quality(decisions, episodes), **models}


def of_episodes(
    dataset: str,
    selection: str,
    episodes: dict[str, dict],
    chosen: list[str],
    task: str | None = None,
    retrieval: dict | None = None,
) -> Selection:
    """The Selection of `chosen` among `episodes` (episode_id -> its row of dataset_episodes)."""
    if not chosen:
        raise ZsbrError(f"--selection {selection} chose no episodes of dataset {dataset!r}")
    chosen = sorted(chosen)
    metas = Counter(episodes[e]["env_meta"] for e in chosen if episodes[e]["env_meta"])
    return Selection(
        dataset=dataset,
        selection=selection,
        task=task,
        episode_ids=chosen,
        num_steps={e: int(episodes[e]["num_steps"]) for e in chosen},
        env_metas=[meta for meta, _ in metas.most_common()],
        dataset_episodes=len(episodes),
        labelled_successes=sum(bool(episodes[e]["success_label"]) for e in chosen),
        retrieval=retrieval,
    )


def retrieval_quality(decisions: dict[str, bool], episodes: dict[str, dict]) -> dict:
    """Accuracy, precision and recall of the decisions against success_label, where labelled."""
    pairs = [
        (decisions[e], bool(episodes[e]["success_label"]))
        for e in decisions
        if episodes[e]["success_label"] is not None
    ]
    tp = sum(r and s for r, s in pairs)
    retrieved = sum(r for r, _ in pairs)
    positives = sum(s for _, s in pairs)
    return {
        "count_decisions": len(decisions),
        "count_labelled": len(pairs),
        "accuracy": sum(r == s for r, s in pairs) / len(pairs) if pairs else None,
        "precision": tp / retrieved if retrieved else None,
        "recall": tp / positives if positives else None,
    }
