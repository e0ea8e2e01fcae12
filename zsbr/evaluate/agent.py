"""A trained policy acting one step at a time, its RNN state carried between steps.

As robomimic's BC_RNN.get_action, the RNN state restarts every `rnn_reset_every` steps (the
training sequence length by default): the policy never saw longer histories in training.
Sampling uses a per-trial torch.Generator, so a trial is reproducible on its own. An image
policy reads each camera's upright frame from the observation's `<camera>_image`.
"""

from __future__ import annotations

import numpy as np
import torch

from zsbr.errors import ZsbrError
from zsbr.sim.episode import IMAGE_SUFFIX
from zsbr.train.checkpoint import Checkpoint


class Agent:
    def __init__(self, ckpt: Checkpoint):
        self.policy = ckpt.policy.eval()
        self.normalizer = ckpt.normalizer
        self.obs_keys = tuple(ckpt.config.data.obs_keys)
        self.image_shapes = dict(self.policy.image_shapes)
        not_square = {c: s for c, s in self.image_shapes.items() if s[0] != s[1]}
        if not_square:
            raise ZsbrError(
                f"the policy was trained on non-square frames {not_square}; robosuite rollouts render square ones"
            )
        self.low_noise = ckpt.config.policy.low_noise_eval
        self.reset_every = ckpt.config.rnn_reset_every
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._state = None
        self._count = 0
        self._generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._count % self.reset_every == 0:
            self._state = None
        widths = self.policy.obs_dims
        parts = []
        for key in self.obs_keys:
            value = self.normalizer(key, obs[key])
            if value.shape != (widths[key],):
                raise ZsbrError(
                    f"env observation {key!r} has shape {value.shape}; the policy was trained on ({widths[key]},)"
                )
            parts.append(value)
        images = {}
        for camera, shape in self.image_shapes.items():
            frame = np.ascontiguousarray(obs[camera + IMAGE_SUFFIX])
            if frame.shape != shape:
                raise ZsbrError(
                    f"env frame of camera {camera!r} has shape {frame.shape}; the policy was trained on {shape}"
                )
            images[camera] = torch.from_numpy(frame)[None, None]
        x = torch.from_numpy(np.concatenate(parts) if parts else np.zeros(0, np.float32))[None, None, :]
        gmm, self._state = self.policy(x, self._state, low_noise=self.low_noise, images=images)
        self._count += 1
        return gmm.sample(self._generator)[0, 0].numpy().astype(np.float64)
