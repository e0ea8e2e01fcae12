"""BC-RNN-GMM: observations -> RNN -> (optional MLP) -> Gaussian mixture over actions.

Behaviour follows robomimic's RNNGMMActorNetwork: every modality is encoded on its own and the
encodings are concatenated (low-dim keys by the identity, each camera by an ImageEncoder); mode means are squashed by tanh (actions live in [-1, 1]);
scales are softplus(raw) + min_std; in low-noise evaluation every scale is 1e-4, so sampling is
nearly picking a mode's mean. The loss is the negative log-likelihood of the demonstrated action.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from zsbr.train.config import PolicyConfig
from zsbr.train.gmm import GMM
from zsbr.train.image_encoder import ImageEncoder

LOW_NOISE_STD = 1e-4


class BCRNNGMM(nn.Module):
    def __init__(
        self,
        obs_dims: dict[str, int],
        action_dim: int,
        config: PolicyConfig,
        image_shapes: dict[str, tuple[int, int, int]] | None = None,
    ):
        super().__init__()
        self.obs_dims = dict(obs_dims)
        self.image_shapes = {c: tuple(s) for c, s in (image_shapes or {}).items()}  # camera -> (H, W, 3)
        self.action_dim = action_dim
        self.config = config
        self.encoders = nn.ModuleDict(
            {
                camera: ImageEncoder(config.conv_channels, config.keypoints, config.image_feature_dim)
                for camera in self.image_shapes
            }
        )
        width = sum(obs_dims.values()) + config.image_feature_dim * len(self.image_shapes)
        rnn = nn.LSTM if config.rnn_type == "LSTM" else nn.GRU
        self.rnn = rnn(width, config.rnn_hidden, config.rnn_layers, batch_first=True)
        layers, width = [], config.rnn_hidden
        for dim in config.mlp_dims:
            layers += [nn.Linear(width, dim), nn.ReLU()]
            width = dim
        self.mlp = nn.Sequential(*layers)
        k, a = config.gmm_modes, action_dim
        self.mean_head = nn.Linear(width, k * a)
        self.scale_head = nn.Linear(width, k * a)
        self.logit_head = nn.Linear(width, k)

    def forward(
        self, obs: torch.Tensor, state=None, low_noise: bool = False, images: dict[str, torch.Tensor] | None = None
    ) -> tuple[GMM, object]:
        """obs (B, T, D) and images (camera -> (B, T, H, W, 3) uint8) -> the action mixture at every
        step (batch shape (B, T)) and the RNN state."""
        if self.encoders:
            obs = torch.cat([obs] + [self.encoders[c](images[c]) for c in self.encoders], dim=-1)
        features, state = self.rnn(obs, state)
        features = self.mlp(features)
        shape = (*features.shape[:-1], self.config.gmm_modes, self.action_dim)
        means = torch.tanh(self.mean_head(features).reshape(shape))
        if low_noise:
            scales = torch.full_like(means, LOW_NOISE_STD)
        else:
            raw = self.scale_head(features).reshape(shape)
            activation = F.softplus if self.config.std_activation == "softplus" else torch.exp
            scales = activation(raw) + self.config.min_std
        return GMM(means, scales, self.logit_head(features)), state

    def loss(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        mask: torch.Tensor | None = None,
        images: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Mean negative log-likelihood over the (sequence, step)s where `mask` is True; over all of
        them, padding included, without a mask (robomimic's way)."""
        log_prob = self(obs, images=images)[0].log_prob(actions)
        if mask is None:
            return -log_prob.mean()
        return -(log_prob * mask).sum() / mask.sum()
