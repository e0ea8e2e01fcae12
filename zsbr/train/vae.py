"""The state-action VAE of Behavior Retrieval (Du et al. 2023): trained on (s, a) pairs, it embeds each pair.

As the authors' embedder (`VAE_KNN` in MaxDu17/BehaviorRetrieval, robomimic's VAE with an N(0, 1)
prior and an unconditioned decoder): the encoder MLP maps the concatenated low-dim observations
and action to the mean and log-variance of the latent; the decoder MLP reconstructs every
modality (each obs key, and the action) from a sample of it. The loss is the mean squared error
of each modality, averaged over the modalities, plus kl_weight x KL(q(z | s, a) || N(0, 1))
summed over latent dimensions. A pair's embedding is the encoder mean with the raw action
appended (the authors' `compute_embeddings`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from zsbr.train.config import BehaviorRetrievalConfig

EMBED_ROWS = 65_536  # pairs embedded per forward pass


def _mlp(width: int, dims: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for dim in dims:
        layers += [nn.Linear(width, dim), nn.ReLU()]
        width = dim
    return nn.Sequential(*layers)


class StateActionVAE(nn.Module):
    def __init__(
        self, widths: tuple[int, ...], latent_dim: int, encoder_dims: tuple[int, ...], decoder_dims: tuple[int, ...]
    ):
        super().__init__()
        self.widths = tuple(widths)  # each modality's width: the obs keys in order, then the action
        self.encoder = _mlp(sum(widths), encoder_dims)
        self.mean = nn.Linear(encoder_dims[-1], latent_dim)
        self.logvar = nn.Linear(encoder_dims[-1], latent_dim)
        self.decoder = nn.Sequential(_mlp(latent_dim, decoder_dims), nn.Linear(decoder_dims[-1], sum(widths)))

    def encode(self, pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = self.encoder(pairs)
        return self.mean(hidden), self.logvar(hidden)

    def losses(self, pairs: torch.Tensor, kl_weight: float) -> dict[str, torch.Tensor]:
        mean, logvar = self.encode(pairs)
        z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
        errors = (self.decoder(z) - pairs).pow(2).split(self.widths, dim=1)
        reconstruction = sum(e.mean() for e in errors) / len(errors)
        kl = -0.5 * (1 + logvar - mean.pow(2) - logvar.exp()).sum(dim=1).mean()
        return {"loss": reconstruction + kl_weight * kl, "reconstruction": reconstruction, "kl": kl}

    @torch.no_grad()
    def embed(self, pairs: np.ndarray) -> np.ndarray:
        """(N, latent + action) float32: the encoder mean of each pair, then its action. Deterministic."""
        was_training = self.training
        self.eval()
        out = []
        for i in range(0, len(pairs), EMBED_ROWS):
            rows = torch.from_numpy(np.ascontiguousarray(pairs[i : i + EMBED_ROWS], dtype=np.float32))
            out.append(torch.cat([self.encode(rows)[0], rows[:, -self.widths[-1] :]], dim=1).numpy())
        self.train(was_training)
        return np.concatenate(out) if out else np.zeros((0, self.mean.out_features + self.widths[-1]), np.float32)


def train_vae(
    pairs: np.ndarray, widths: tuple[int, ...], config: BehaviorRetrievalConfig, seed: int, progress: bool = True
) -> tuple[StateActionVAE, list[float]]:
    """Adam on shuffled passes over `pairs` (N, sum(widths)), a batch's leftover rows dropped as the
    authors' DataLoader(drop_last=True) does; seeded by `seed` alone, without touching torch's
    global random state. Returns the VAE (in eval mode) and the loss of every step."""
    data = torch.from_numpy(np.ascontiguousarray(pairs, dtype=np.float32))
    batch_size = min(config.vae_batch_size, len(data))
    rng = np.random.default_rng(seed)
    losses: list[float] = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        vae = StateActionVAE(widths, config.latent_dim, config.encoder_dims, config.decoder_dims)
        optimizer = torch.optim.Adam(vae.parameters(), lr=config.vae_lr)
        order, position = np.zeros(0, dtype=np.int64), 0
        for _ in tqdm(range(config.vae_steps), desc="behavior retrieval VAE", unit="step", disable=not progress):
            if position + batch_size > len(order):
                order, position = rng.permutation(len(data)), 0
            loss = vae.losses(data[order[position : position + batch_size]], config.kl_weight)["loss"]
            position += batch_size
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
    return vae.eval(), losses
