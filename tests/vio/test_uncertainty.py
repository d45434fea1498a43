"""The VIO uncertainty summaries against numpy computed by hand."""

import numpy as np
import pytest
import torch

from examples.vio_mha.uncertainty import SequenceUncertainty, summarise


def item(outputs, hits, noise=None, name="07", condition="vision"):
    f = outputs.shape[1]
    return SequenceUncertainty(name, condition, outputs, torch.zeros(f, 6),
                               torch.full((6,), 0.01) if noise is None else noise, hits)


def test_predictive_variance_is_epistemic_plus_the_models_own_noise():
    g = torch.Generator().manual_seed(0)
    out = torch.randn(50, 20, 12, generator=g) * 0.1
    u = item(out, torch.ones(20, dtype=torch.bool))
    o = out.double().numpy()
    expected = o[..., :6].var(0, ddof=1) + np.exp(o[..., 6:]).mean(0)
    np.testing.assert_allclose(u.variance.numpy(), expected, rtol=1e-5)
    plain = item(out[..., :6], torch.ones(20, dtype=torch.bool), noise=torch.full((6,), 0.5))
    np.testing.assert_allclose(plain.variance.numpy(), o[..., :6].var(0, ddof=1) + 0.5, rtol=1e-5)
    # sampled trajectories carry the noise: with zero epistemic spread the path still spreads
    still = item(torch.zeros(40, 30, 6), torch.ones(30, dtype=torch.bool), noise=torch.full((6,), 1e-4))
    assert still.position_mean_std()[1][-1].max() > 0


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")  # constant stds: Spearman undefined
def test_std_ratio_compares_the_same_hit_intervals_degraded_and_nominal():
    f = 12
    hits = torch.zeros(f, dtype=torch.bool)
    hits[[1, 2, 7]] = True
    nominal_s = torch.full((8, f, 6), np.log(0.01))
    degraded_s = nominal_s.clone()
    degraded_s[:, hits] = np.log(0.04)  # four times the variance where hit: twice the std
    degraded_s[:, ~hits] = np.log(9.0)  # unhit intervals must not enter
    zeros = torch.zeros(8, f, 6)
    nominal = [item(torch.cat([zeros, nominal_s], -1), torch.ones(f, dtype=torch.bool), condition="nominal")]
    degraded = [item(torch.cat([zeros, degraded_s], -1), hits)]
    s = summarise(degraded, nominal)
    assert s["intervals"] == 3
    assert s["std_ratio"] == pytest.approx([2.0] * 6, rel=1e-5) and s["mean_std_ratio"] == pytest.approx(2.0, rel=1e-5)
    assert s["mean_std"] == pytest.approx([0.2] * 6, rel=1e-5)
