"""Training with degradations mixed in, and the network that predicts its own log-variance."""

import math

import numpy as np
import pytest
import torch

import laplace_toolkit as lt
from examples.vio_mha.data.degrade import DEGRADATIONS, degradation_seed, degrade_sequence
from examples.vio_mha.data.windows import SequenceTensors
from examples.vio_mha.models import TINY, build_model
from examples.vio_mha.train import (
    MIX_SEP,
    TrainConfig,
    _init_head,
    eval_loader,
    mix_degradations,
    mixed_eval_loader,
    train_loader,
    train_model,
    training_likelihood,
)


def sequence(name, f=41, seed=0):
    g = torch.Generator().manual_seed(seed)
    return SequenceTensors(name, torch.randint(1, 255, (f, 3, *TINY.image_size), generator=g, dtype=torch.uint8),
                           torch.randn(f - 1, 10, 6, generator=g), torch.randn(f - 1, 6, generator=g) * 0.1,
                           np.zeros((f, 4, 4)), np.zeros(f - 1, dtype=bool))


def test_mixed_data_holds_every_preset_and_windows_are_drawn_from_all():
    data = {"00": sequence("00"), "05": sequence("05", seed=1)}
    mixed = mix_degradations(data)
    assert set(mixed) == {f"{n}{MIX_SEP}{p}" for n in data for p in DEGRADATIONS}
    assert mixed[f"00{MIX_SEP}nominal"] is data["00"]
    expected, _ = degrade_sequence(data["05"], DEGRADATIONS["vision"], degradation_seed("vision", "05"))
    assert torch.equal(mixed[f"05{MIX_SEP}vision"].images, expected.images)
    seen = {}
    for epoch in range(20):
        for key, start, length in train_loader(mixed, TrainConfig(window_lengths=(10, 10)), epoch).windows:
            assert length == 10 and start + length < 41
            seen[key] = seen.get(key, 0) + 1
    assert set(seen) == set(mixed)  # every copy is used
    counts = np.array(list(seen.values()))
    assert counts.min() > 0.4 * counts.mean()  # drawn uniformly, not one preset only
    fit = mixed_eval_loader(mixed, 10, seed=0).windows
    per_sequence = {}
    for key, start, _ in fit:  # one pass: every window of every sequence exactly once, from one copy
        per_sequence.setdefault(key.split(MIX_SEP)[0], []).append(start)
    assert {k: sorted(v) for k, v in per_sequence.items()} == {"00": [0, 10, 20, 30], "05": [0, 10, 20, 30]}


def test_nll_network_outputs_means_then_log_variances_with_the_beta_offsets():
    torch.manual_seed(0)
    plain, het = build_model("mha", TINY), build_model("mha_nll", TINY)
    assert het.predicts_variance and not plain.predicts_variance and het.kind == "mha"
    images, imu = torch.randn(2, 4, 3, *TINY.image_size), torch.randn(2, 3, 10, 6)
    with torch.no_grad():
        het.head.weight.zero_()
        het.head.bias.zero_()
        out = het(images, imu)
    assert out.shape == (2, 3, 12) and het.poses(out).shape == (2, 3, 6)
    torch.testing.assert_close(out[..., 6:9], torch.zeros(2, 3, 3))
    torch.testing.assert_close(out[..., 9:], torch.full((2, 3, 3), -math.log(1000.0)))  # rotation noise 1/β
    assert isinstance(training_likelihood(het), lt.HeteroscedasticGaussianLikelihood)
    assert isinstance(training_likelihood(plain), lt.GaussianLikelihood)


def test_init_head_starts_at_the_mean_motion_and_the_weighted_target_variance():
    data = {"00": sequence("00")}
    het = build_model("mha_nll", TINY)
    _init_head(het, data, beta=1000.0)
    with torch.no_grad():
        het.head.weight.zero_()
        out = het(torch.randn(1, 3, 3, *TINY.image_size), torch.randn(1, 2, 10, 6))[0, 0]
    targets = data["00"].targets
    torch.testing.assert_close(out[:6], targets.mean(0), atol=1e-6, rtol=1e-5)
    weights = torch.tensor([1.0, 1.0, 1.0, 1000.0, 1000.0, 1000.0])
    level = (weights * targets.var(0)).mean()
    torch.testing.assert_close(out[6:].exp(), level / weights, rtol=1e-4, atol=0)


def test_windows_that_span_an_imu_gap_are_skipped_in_training_validation_and_the_fit():
    seq = sequence("00", f=61)
    seq.imu_gaps[[17, 44]] = True
    mixed = mix_degradations({"00": seq})
    gaps = {17, 44}
    for epoch in range(10):
        for key, start, length in train_loader(mixed, TrainConfig(window_lengths=(10, 10)), epoch).windows:
            assert not gaps & set(range(start, start + length))
    starts = [s for _, s, _ in eval_loader({"00": seq}, 10).windows]
    assert starts == [0, 20, 30, 50]  # 10–19 and 40–49 hold a gap
    assert sorted(s for _, s, _ in mixed_eval_loader(mixed, 10).windows) == [0, 20, 30, 50]


def test_a_variance_network_starts_from_its_mean_network_and_the_residual_variance():
    from examples.vio_mha.train import start_from_mean_network

    torch.manual_seed(0)
    data = {"00": sequence("00", f=31)}
    mean_net, het = build_model("mha", TINY).eval(), build_model("mha_nll", TINY).eval()
    loader = eval_loader(data, 10)
    start_from_mean_network(het, mean_net, loader)
    (images, imu), y = next(iter(loader))
    with torch.no_grad():
        m, h = mean_net(images, imu), het(images, imu)
        torch.testing.assert_close(h[..., :6], m)  # the same poses
        residual = torch.cat([mean_net(i, u) - t for (i, u), t in loader]).reshape(-1, 6)
        expected = (residual ** 2).mean(0)
        torch.testing.assert_close(h[..., 6:].exp(), expected.expand_as(h[..., 6:]), rtol=1e-4, atol=0)
    with pytest.raises(ValueError, match="cannot start"):
        train_model("mha_nll", data, data, "tiny", TrainConfig(epochs=1), start_from=build_model("soft", TINY))


def _two_sequences():
    return {"00": sequence("00", f=31, seed=1), "01": sequence("01", f=31, seed=2)}


def test_noise_head_with_a_huge_penalty_predicts_the_log_mean_square_residual():
    """Closed form: with ρ → ∞ the weights vanish and s_d is the constant minimising mean ½(s + r² e^{−s}),
    log mean r²_d; the means are untouched."""
    from examples.vio_mha.train import fit_noise_head

    torch.manual_seed(0)
    het = build_model("mha_nll", TINY).eval()
    loader = eval_loader(_two_sequences(), 10)
    with torch.no_grad():
        before = torch.cat([het(i, u) for (i, u), _ in loader])
    assert fit_noise_head(het, loader, penalties=(1e9,)) == [1e9] * 6
    with torch.no_grad():
        after = torch.cat([het(i, u) for (i, u), _ in loader])
        targets = torch.cat([t for _, t in loader])
    torch.testing.assert_close(after[..., :6], before[..., :6])
    expected = ((before[..., :6] - targets) ** 2).reshape(-1, 6).mean(0).log()
    torch.testing.assert_close(after[..., 6:].reshape(-1, 6), expected.expand(after[..., 6:].reshape(-1, 6).shape),
                               rtol=0, atol=1e-3)
    with pytest.raises(ValueError, match="no variance"):
        fit_noise_head(build_model("mha", TINY), loader)


def test_noise_head_is_a_minimum_of_its_penalised_nll():
    """The refitted head rows minimise mean ½(s + r² e^{−s}) + ½ρ‖w‖² (w: the weights on the standardised head
    input), evaluated here from the model's outputs: no random nudge of the rows lowers it."""
    from examples.vio_mha.train import _head_inputs, fit_noise_head

    torch.manual_seed(0)
    het = build_model("mha_nll", TINY).eval()
    loader = eval_loader(_two_sequences(), 10)
    rho = 1e-2
    fit_noise_head(het, loader, penalties=(rho,))
    h, _ = _head_inputs(het, loader)
    std = h.std(0).clamp_min(1e-6)
    targets = torch.cat([t for _, t in loader]).reshape(-1, 6).double()

    def objective() -> float:
        with torch.no_grad():
            out = torch.cat([het(i, u) for (i, u), _ in loader]).reshape(-1, 12).double()
            s, r2 = out[:, 6:], (out[:, :6] - targets) ** 2
            w = het.head.weight[6:].double().T * het.output_scale[6:].double() * std[:, None]
            return float((0.5 * (s + r2 * torch.exp(-s))).mean(0).sum() + 0.5 * rho * (w ** 2).sum())

    best = objective()
    weight, bias = het.head.weight.data.clone(), het.head.bias.data.clone()
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        het.head.weight.data[6:] = weight[6:] + 1e-3 * torch.randn(weight[6:].shape, generator=gen)
        het.head.bias.data[6:] = bias[6:] + 1e-3 * torch.randn(6, generator=gen)
        assert objective() >= best - 1e-7
    het.head.weight.data, het.head.bias.data = weight, bias


def test_a_trained_variance_network_gets_its_noise_head_fitted_once_and_saved(tmp_path):
    from examples.vio_mha.train import load_model

    data = _two_sequences()
    config = TrainConfig(epochs=1, batch_size=4)
    model, history = train_model("mha_nll", data, data, "tiny", config, tmp_path / "m.pt", progress=False)
    assert len(history["noise_head_penalties"]) == 6
    loaded = load_model(tmp_path / "m.pt")
    torch.testing.assert_close(loaded.head.weight, model.head.weight)
    again, _ = train_model("mha_nll", data, data, "tiny", config, tmp_path / "m.pt", progress=False)
    torch.testing.assert_close(again.head.weight, model.head.weight)  # a finished run is not refitted


def test_leave_one_sequence_out_picks_a_weak_penalty_for_a_real_signal_and_the_strongest_for_none():
    """Synthetic truth: r ~ N(0, e^{x w}) with a strong w on feature 0 (output 0), and r independent of x
    (output 1). Held-out NLL favours fitting the signal and shrinking the noise-only weights to zero."""
    from examples.vio_mha.train import choose_penalties

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(3000, 8, generator=gen, dtype=torch.float64)
    s_true = torch.stack([1.5 * x[:, 0], torch.zeros(3000, dtype=torch.float64)], 1)
    r = torch.randn(3000, 2, generator=gen, dtype=torch.float64) * (s_true / 2).exp()
    groups = torch.arange(3000) % 3
    penalties = (1e-3, 1e-1, 10.0, 1e4)
    chosen = choose_penalties(x, r ** 2, groups, penalties)
    assert chosen[0] <= 1e-1 and chosen[1] >= 10.0
    assert choose_penalties(x, r ** 2, torch.zeros(3000, dtype=torch.long), penalties) == [1e4, 1e4]


def test_sequence_groups_count_a_sequence_and_its_degraded_copies_as_one():
    from examples.vio_mha.train import MIX_SEP, sequence_groups

    base = _two_sequences()
    mixed = {f"{n}{MIX_SEP}{p}": s for p in ("nominal", "vision") for n, s in base.items()}
    loader = eval_loader(mixed, 10)
    groups = sequence_groups(loader)
    frames = torch.cat([t for _, t in loader]).reshape(-1, 6)
    assert len(groups) == len(frames) and sorted(groups.unique().tolist()) == [0, 1]
    # each base sequence contributes the frames of both its copies
    per_copy = {n: sum(ln for batch in loader.batches() for name, _, ln in batch if name == n) for n in mixed}
    assert int((groups == 0).sum()) == per_copy[f"00{MIX_SEP}nominal"] + per_copy[f"00{MIX_SEP}vision"]
    assert int((groups == 1).sum()) == per_copy[f"01{MIX_SEP}nominal"] + per_copy[f"01{MIX_SEP}vision"]
