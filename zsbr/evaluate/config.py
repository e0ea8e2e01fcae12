"""`zsbr evaluate`'s settings: which run, how many seeded trials, in which env; validated on
construction. The flags of `zsbr evaluate` are made from its fields (zsbr.flags)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.evaluate.env import parse_env_meta
from zsbr.flags import option
from zsbr.train import run_dir


@dataclass(frozen=True)
class EvalJobConfig:
    run: str = option(positional=True, help="run directory written by zsbr train")
    trials: int = option(100, help="rollouts (default %(default)s)")
    seed: int = option(0, help="seeds the initial states and the actions of every trial (default %(default)s)")
    workers: int = option(1, help="rollout processes")
    horizon: int | None = option(None, help="steps per rollout (default: the run's eval.horizon)")
    checkpoint: str | None = option(None, help="a checkpoint file (default: RUN/checkpoints/last.pt)")
    env_meta: str | None = option(None, help="JSON env_args file (default: the training episodes' env_meta)")
    env_name: str | None = option(None, help="for runs trained on several envs: the env to evaluate in")
    video_trials: int = 0  # record this many first trials (zsbr evaluate --video [--video-trials N])

    def __post_init__(self):
        if self.trials < 1 or self.workers < 1:
            raise ZsbrError(f"evaluate: trials ({self.trials}) and workers ({self.workers}) must be >= 1")
        if self.horizon is not None and self.horizon < 1:
            raise ZsbrError(f"evaluate: horizon must be >= 1, got {self.horizon}")
        if self.video_trials < 0:
            raise ZsbrError("evaluate: video trials must be >= 0")

    @property
    def checkpoint_path(self) -> Path:
        return (
            Path(self.checkpoint)
            if self.checkpoint
            else Path(self.run) / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT
        )

    def resolved_env_meta(self) -> dict:
        if self.env_meta:
            try:
                return parse_env_meta(Path(self.env_meta).read_text(), self.env_meta)
            except OSError as exc:
                raise ZsbrError(f"--env-meta {self.env_meta}: {exc}") from exc
        selection = run_dir.read_json(Path(self.run), run_dir.SELECTION_FILE)
        metas = selection["env_metas"]
        if not any(_names_env(m) for m in metas):
            formats = sorted({json.loads(m).get("format") or "unknown" for m in metas})
            detail = f"env_meta of format {', '.join(formats)}" if formats else "no env_meta"
            raise ZsbrError(
                f"run {self.run}: dataset {selection['dataset']!r} has no evaluation environment: its episodes "
                f"record no simulator env ({detail}), as LeRobot and RLDS sources do not; to roll out in "
                "robosuite anyway, pass --env-meta FILE (robomimic env_args JSON)"
            )
        recorded = [parse_env_meta(m, f"run {self.run}") for m in metas]
        parsed = [m for m in recorded if m["env_name"] == self.env_name] if self.env_name else recorded
        if len(parsed) != 1:
            names = sorted({m["env_name"] for m in recorded})
            raise ZsbrError(
                f"run {self.run}: {len(parsed)} env_meta values match (envs of its episodes: {names}); "
                "choose one with --env-name NAME or pass --env-meta FILE"
            )
        return parsed[0]


def _names_env(env_meta: str) -> bool:
    """Whether an episode's env_meta describes a simulator env (robomimic env_args have env_name);
    text that is not a JSON object counts as one, for parse_env_meta to refuse by name."""
    try:
        meta = json.loads(env_meta)
    except ValueError:
        return True
    return not isinstance(meta, dict) or "env_name" in meta
