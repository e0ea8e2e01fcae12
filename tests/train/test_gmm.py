import torch
import torch.distributions as D

from zsbr.train.gmm import GMM


def _random_gmm(batch=(4, 3), modes=5, dim=7, seed=0) -> GMM:
    g = torch.Generator().manual_seed(seed)
    return GMM(
        means=torch.randn(*batch, modes, dim, generator=g),
        scales=torch.rand(*batch, modes, dim, generator=g) + 0.05,
        logits=torch.randn(*batch, modes, generator=g) * 2,
    )


def test_log_prob_equals_torch_distributions():
    gmm = _random_gmm()
    actions = torch.randn(4, 3, 7, generator=torch.Generator().manual_seed(1))
    reference = D.MixtureSameFamily(
        D.Categorical(logits=gmm.logits), D.Independent(D.Normal(gmm.means, gmm.scales), 1)
    ).log_prob(actions)
    torch.testing.assert_close(gmm.log_prob(actions), reference, rtol=1e-5, atol=1e-5)


def test_seeded_samples_repeat_and_come_from_the_modes():
    gmm = _random_gmm(batch=(2000,), modes=3, dim=2)
    gmm.scales = torch.full_like(gmm.scales, 1e-4)
    a = gmm.sample(torch.Generator().manual_seed(3))
    b = gmm.sample(torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    distance = (a[:, None, :] - gmm.means).abs().amax(-1).amin(-1)
    assert distance.max() < 1e-2
    # modes are drawn with their weights: mode frequencies follow softmax(logits) on average
    chosen = (a[:, None, :] - gmm.means).abs().amax(-1).argmin(-1)
    weights = torch.softmax(gmm.logits, -1)
    picked = weights.gather(-1, chosen[:, None]).mean()
    assert abs(picked - (weights**2).sum(-1).mean()) < 0.05


def test_masked_loss_averages_over_real_steps_only():
    from zsbr.train.config import PolicyConfig
    from zsbr.train.policy import BCRNNGMM

    torch.manual_seed(0)
    policy = BCRNNGMM({"a": 3}, 2, PolicyConfig(rnn_hidden=8))
    obs, actions = torch.randn(4, 5, 3), torch.rand(4, 5, 2) * 2 - 1
    mask = torch.rand(4, 5) > 0.3
    log_prob = policy(obs)[0].log_prob(actions)
    torch.testing.assert_close(policy.loss(obs, actions, mask), -log_prob[mask].mean())
    torch.testing.assert_close(policy.loss(obs, actions), -log_prob.mean())
