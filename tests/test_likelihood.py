import math

import torch

import laplace_toolkit as lt


def test_nll_matches_closed_form_and_loss_weights():
    lik = lt.GaussianLikelihood([1.0, 4.0])
    mean = torch.tensor([[0.0, 1.0]])
    y = torch.tensor([[1.0, 0.0]])
    nll = lik.nll(mean, y)
    ref = torch.tensor([[0.5 * math.log(2 * math.pi) + 0.5, 0.5 * math.log(2 * math.pi / 4) + 2.0]])
    torch.testing.assert_close(nll, ref)
    torch.testing.assert_close(lik.loss(mean, y), torch.tensor(0.5 * (1.0 + 4.0)))


def test_sampled_targets_have_the_likelihood_variance():
    lik = lt.GaussianLikelihood(torch.tensor([1.0, 1000.0]))
    out = torch.zeros(200000, 2)
    s = lik.sample(out, torch.Generator().manual_seed(0))
    torch.testing.assert_close(s.var(0), torch.tensor([1.0, 1e-3]), rtol=0.02, atol=0)
