"""A Gaussian mixture over actions with diagonal components: log-likelihood and seeded sampling.

Written out rather than through torch.distributions so sampling can take a torch.Generator
(seeded evaluation trials); tests check log_prob against torch.distributions.MixtureSameFamily.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@dataclass
class GMM:
    means: torch.Tensor  # (..., K, A)
    scales: torch.Tensor  # (..., K, A), > 0
    logits: torch.Tensor  # (..., K), unnormalised mode weights

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        """log p(actions) for actions of shape (..., A); returns shape (...)."""
        z = (actions.unsqueeze(-2) - self.means) / self.scales
        per_mode = (-0.5 * z.square() - self.scales.log() - _HALF_LOG_2PI).sum(-1)
        return torch.logsumexp(torch.log_softmax(self.logits, -1) + per_mode, -1)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """One action per leading index: pick a mode by its weight, then draw from it."""
        probs = torch.softmax(self.logits, -1)
        flat = probs.reshape(-1, probs.shape[-1])
        mode = torch.multinomial(flat, 1, generator=generator).reshape(probs.shape[:-1])
        index = mode[..., None, None].expand(*mode.shape, 1, self.means.shape[-1])
        mean = self.means.gather(-2, index).squeeze(-2)
        scale = self.scales.gather(-2, index).squeeze(-2)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + scale * noise
