"""The shipped task catalog (jobs/tasks.toml): the paper's tasks and the generic detection prompts."""

from __future__ import annotations

import tomllib
from pathlib import Path

from zsbr import resources
from zsbr.errors import ZsbrError

CATALOG_PATH = resources.catalog_path()


def load(path: Path = CATALOG_PATH) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ZsbrError(f"task catalog {path}: {exc}") from exc


def catalog_tasks(path: Path = CATALOG_PATH) -> dict[str, dict]:
    """Each catalog task with the defaults filled in."""
    spec = load(path)
    defaults = spec.get("defaults", {})
    return {name: {**defaults, **task} for name, task in spec.get("tasks", {}).items()}


def detection_prompts_for_ranking(path: Path = CATALOG_PATH) -> list[str]:
    """Every catalog detection prompt plus the generic ones, deduplicated in order."""
    prompts: list[str] = []
    for task in catalog_tasks(path).values():
        prompts.extend(task["detect"])
    prompts.extend(load(path).get("embed", {}).get("generic_detection_prompts", []))
    return list(dict.fromkeys(prompts))
