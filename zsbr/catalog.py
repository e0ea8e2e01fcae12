"""The shipped task catalog (jobs/tasks.toml): the paper's tasks, the defaults every task starts
from, and the generic detection prompts."""

from __future__ import annotations

from pathlib import Path

from zsbr import config, resources
from zsbr.models.families import DETECTORS
from zsbr.models.identity import DEFAULT_CLIP, DEFAULT_DETECTOR, detector_family

CATALOG_PATH = resources.catalog_path()


def load(path: Path = CATALOG_PATH) -> dict:
    return config.read_file(path, "task catalog")


def default_threshold(detector: str) -> float:
    """The detection threshold of a task that sets none: the paper's 0.1 for OWL-ViT v1, 0 for
    OWLv2 (whose scores run lower)."""
    return DETECTORS[detector_family(detector)].default_threshold


def with_defaults(task: dict, path: Path = CATALOG_PATH) -> dict:
    """A task's fields (None: not given) over the catalog's [defaults]; where neither sets them,
    the models are zsbr.models' defaults and the threshold default_threshold(detector)."""
    return _with_defaults(task, load(path))


def _with_defaults(task: dict, spec: dict) -> dict:
    given = {key: value for key, value in task.items() if value is not None}
    fields = {"detector": DEFAULT_DETECTOR, "clip": DEFAULT_CLIP, **spec.get("defaults", {}), **given}
    return {"threshold": default_threshold(fields["detector"]), **fields}


def catalog_tasks(path: Path = CATALOG_PATH) -> dict[str, dict]:
    """Each catalog task with the defaults filled in."""
    spec = load(path)
    return {name: _with_defaults(task, spec) for name, task in spec.get("tasks", {}).items()}


def catalog_sequences(path: Path = CATALOG_PATH) -> dict[str, dict]:
    """Each catalog sub-goal sequence (`[sequences.NAME]`) as written."""
    return dict(load(path).get("sequences", {}))


def detection_prompts_for_ranking(path: Path = CATALOG_PATH) -> list[str]:
    """Every catalog detection prompt that is not a generic one, in order, then the generic ones.

    The order is part of the ranking an embed records (zsbr.embed.runs.Ranking): a new catalog
    task whose detection prompt is already here (a generic one included) leaves it unchanged."""
    spec = load(path)
    generic = list(dict.fromkeys(spec.get("embed", {}).get("generic_detection_prompts", [])))
    prompts = [prompt for task in spec.get("tasks", {}).values() for prompt in _with_defaults(task, spec)["detect"]]
    return [*dict.fromkeys(p for p in prompts if p not in generic), *generic]
