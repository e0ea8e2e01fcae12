"""Checkpoints: the policy's weights with everything needed to rebuild and run it.

A checkpoint holds the run's config, the observation layout (keys and widths, in order, and
each camera's frame shape), the
action width, the observation statistics, the optimizer state and the progress counters. It is
written to a temporary file and renamed, so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from zsbr import __version__
from zsbr.errors import ZsbrError
from zsbr.storage.atomic import atomic_output
from zsbr.train.config import TrainConfig
from zsbr.train.normalize import ObsNormalizer
from zsbr.train.policy import BCRNNGMM

FORMAT = 1


@dataclass
class Checkpoint:
    config: TrainConfig
    policy: BCRNNGMM
    normalizer: ObsNormalizer
    progress: dict  # step, epoch, samples
    optimizer_state: dict


def save(
    path: Path,
    policy: BCRNNGMM,
    optimizer: torch.optim.Optimizer,
    config: TrainConfig,
    normalizer: ObsNormalizer,
    progress: dict,
) -> None:
    payload = {
        "format": FORMAT,
        "zsbr_version": __version__,
        "config": config.to_dict(),
        "obs_dims": dict(policy.obs_dims),
        "image_shapes": {camera: list(shape) for camera, shape in policy.image_shapes.items()},
        "action_dim": policy.action_dim,
        "normalizer": normalizer.stats,
        "progress": dict(progress),
        "model": policy.state_dict(),
        "optimizer": optimizer.state_dict(),
    }
    with atomic_output(path) as tmp:
        torch.save(payload, tmp)


def load(path: Path) -> Checkpoint:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError) as exc:
        raise ZsbrError(f"cannot read checkpoint {path}: {exc}") from exc
    if payload.get("format") != FORMAT:
        raise ZsbrError(f"checkpoint {path} has format {payload.get('format')!r}; this zsbr reads format {FORMAT}")
    config = TrainConfig.from_dict(payload["config"], f"checkpoint {path}")
    policy = BCRNNGMM(payload["obs_dims"], payload["action_dim"], config.policy, payload.get("image_shapes"))
    policy.load_state_dict(payload["model"])
    policy.eval()
    return Checkpoint(config, policy, ObsNormalizer(payload["normalizer"]), payload["progress"], payload["optimizer"])
