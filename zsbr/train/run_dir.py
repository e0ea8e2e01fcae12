"""The layout of a run directory (--out): what training writes and evaluation and compare read.

config.json             the resolved TrainConfig
selection.json          the selected episode ids, counts, retrieval quality, env_meta
metrics.jsonl           one line per epoch (and one for a final partial epoch)
summary.json            written when training ends
checkpoints/            last.pt at every epoch's end (the resume point), step_<N>.pt every few epochs
behavior_retrieval/     --selection behavior_retrieval: vae.pt, scores.parquet, retrieval.json
eval/<name>.json        one file per evaluation (its config, every trial, the summary)
eval/<name>_videos/     optional rollout videos
"""

from __future__ import annotations

import json
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.storage.atomic import atomic_output

CONFIG_FILE = "config.json"
SELECTION_FILE = "selection.json"
METRICS_FILE = "metrics.jsonl"
SUMMARY_FILE = "summary.json"
CHECKPOINT_DIR = "checkpoints"
BEHAVIOR_RETRIEVAL_DIR = "behavior_retrieval"
LAST_CHECKPOINT = "last.pt"
EVAL_DIR = "eval"


def checkpoint_name(step: int) -> str:
    return f"step_{step:09d}.pt"


def read_json(run: Path, name: str) -> dict:
    path = Path(run) / name
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ZsbrError(f"{run} is not a finished training run: {name} is missing") from exc
    except ValueError as exc:
        raise ZsbrError(f"{path}: {exc}") from exc


def write_json(path: Path, value: dict) -> None:
    """Write through a temporary file so a reader never sees half a file."""
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(value, indent=2) + "\n")
