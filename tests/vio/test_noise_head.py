"""mha_nll's noise model: a power law in the predicted motion and a log-linear map of what the camera
delivered, refitted on held-out windows."""

import math

import numpy as np
import pytest
import torch

from examples.vio_mha.data.degrade import Degradation, degrade_sequence
from examples.vio_mha.data.windows import MIX_SEP
from examples.vio_mha.models import TINY, build_model
from examples.vio_mha.models.networks import (
    AGREEMENT_FLOOR,
    SENSOR_FLOOR,
    camera_features,
    gyroscope_yaw,
    sensor_features,
)
from examples.vio_mha.noise_head import (
    choose_penalties,
    fit_motion_noise,
    fit_noise_head,
    motion_features,
    noise_fit_data,
    penalty_matrix,
    sequence_groups,
)
from examples.vio_mha.train import eval_loader

from .test_train import sequence


def _two_sequences():
    return {"00": sequence("00", f=31, seed=1), "01": sequence("01", f=31, seed=2)}


def _outputs(model, loader):
    with torch.no_grad():
        return torch.cat([model(i, u) for (i, u), _ in loader]).reshape(-1, 12).double()


def test_the_log_variance_adds_gain_times_log_motion_to_the_head_rows():
    """Closed form of the forward pass: s = head rows + log(|μ| + ε) Gᵀ, the poses untouched."""
    torch.manual_seed(0)
    het = build_model("mha_nll", TINY).eval()
    loader = eval_loader(_two_sequences(), 10)
    before = _outputs(het, loader)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        het.noise_gain.copy_(torch.randn(6, 6, generator=gen))
        het.noise_floor.copy_(torch.rand(6, generator=gen) * 0.1 + 1e-3)
    after = _outputs(het, loader)
    torch.testing.assert_close(after[:, :6], before[:, :6])
    expected = before[:, 6:] + torch.log(before[:, :6].abs() + het.noise_floor.double()) @ het.noise_gain.double().T
    torch.testing.assert_close(after[:, 6:], expected, rtol=1e-5, atol=1e-5)


def test_with_a_huge_penalty_the_noise_is_the_log_mean_square_residual():
    """Closed form: with ρ → ∞ the gain vanishes and s_d is the constant minimising mean ½(s + r² e^{−s}),
    log mean r²_d; the means are untouched."""
    torch.manual_seed(0)
    het = build_model("mha_nll", TINY).eval()
    loader = eval_loader(_two_sequences(), 10)
    before = _outputs(het, loader)
    chosen = fit_noise_head(het, loader, penalties=(1e9,))
    assert chosen["penalties"] == [1e9] * 6
    after = _outputs(het, loader)
    targets = torch.cat([t for _, t in loader]).reshape(-1, 6).double()
    torch.testing.assert_close(after[:, :6], before[:, :6])
    expected = ((before[:, :6] - targets) ** 2).mean(0).log()
    torch.testing.assert_close(after[:, 6:], expected.expand_as(after[:, 6:]), rtol=0, atol=1e-3)
    assert het.head.weight[6:].abs().sum() == 0
    with pytest.raises(ValueError, match="no variance"):
        fit_noise_head(build_model("mha", TINY), loader)


def test_the_fitted_noise_is_a_minimum_of_its_penalised_nll():
    """The fit minimises mean ½(s + r² e^{−s}) + ½ρ‖w‖², w the gains on the standardised log-motion features,
    evaluated here from the model's outputs: no random nudge of the gain or the biases lowers it."""
    torch.manual_seed(0)
    het = build_model("mha_nll", TINY).eval()
    loader = eval_loader(_two_sequences(), 10)
    rho = 1e-2
    fit_noise_head(het, loader, penalties=(rho,), fractions=(0.1,))
    targets = torch.cat([t for _, t in loader]).reshape(-1, 6).double()
    _, mu, _ = noise_fit_data(het, loader)
    std = motion_features(mu, het.noise_floor.double()).std(0)

    def objective() -> float:
        out = _outputs(het, loader)
        s, r2 = out[:, 6:], (out[:, :6] - targets) ** 2
        w = het.noise_gain.double().T * std[:, None]
        return float((0.5 * (s + r2 * torch.exp(-s))).mean(0).sum() + 0.5 * rho * (w ** 2).sum())

    best = objective()
    gain, bias = het.noise_gain.clone(), het.head.bias.data.clone()
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        het.noise_gain.copy_(gain + 1e-3 * torch.randn(6, 6, generator=gen))
        het.head.bias.data[6:] = bias[6:] + 1e-3 * torch.randn(6, generator=gen)
        assert objective() >= best - 1e-7
    het.noise_gain.copy_(gain)
    het.head.bias.data = bias


def test_a_noise_proportional_to_the_motion_is_recovered():
    """Synthetic truth: r = |μ|·0.1·ε with |μ| log-uniform over three decades, independent per output, so
    log r² = 2 log|μ| + const: the fitted gain is 2 on each output's own motion and 0 across, and the
    constant is log 0.01 (ε tiny against μ)."""
    gen = torch.Generator().manual_seed(0)
    n = 3000
    mu = 10.0 ** (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 3 - 3)
    mu = mu * torch.where(torch.rand(n, 6, generator=gen) < 0.5, -1.0, 1.0).double()
    r = mu.abs() * 0.1 * torch.randn(n, 6, generator=gen, dtype=torch.float64)
    floor, gain, constant, chosen = fit_motion_noise(mu, r ** 2, torch.arange(n) % 3, fractions=(1e-3,))
    torch.testing.assert_close(floor, 1e-3 * mu.abs().mean(0))
    torch.testing.assert_close(gain, 2.0 * torch.eye(6, dtype=torch.float64), rtol=0, atol=0.1)
    torch.testing.assert_close(constant, torch.full((6,), math.log(0.01), dtype=torch.float64), rtol=0, atol=0.3)
    assert chosen["floor_fraction"] == 1e-3 and len(chosen["penalties"]) == 6


def test_leave_one_sequence_out_picks_a_weak_penalty_for_a_real_signal_and_the_strongest_for_none():
    """Synthetic truth: r ~ N(0, e^{x w}) with a strong w on feature 0 (output 0), and r independent of x
    (output 1). Held-out NLL favours fitting the signal and shrinking the noise-only weights to zero."""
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
    base = _two_sequences()
    mixed = {f"{n}{MIX_SEP}{p}": s for p in ("nominal", "vision") for n, s in base.items()}
    loader = eval_loader(mixed, 10)
    groups = sequence_groups(loader)
    frames = torch.cat([t for _, t in loader]).reshape(-1, 6)
    assert len(groups) == len(frames) and sorted(groups.unique().tolist()) == [0, 1]
    per_copy = {n: sum(ln for batch in loader.batches() for name, _, ln in batch if name == n) for n in mixed}
    assert int((groups == 0).sum()) == per_copy[f"00{MIX_SEP}nominal"] + per_copy[f"00{MIX_SEP}vision"]
    assert int((groups == 1).sum()) == per_copy[f"01{MIX_SEP}nominal"] + per_copy[f"01{MIX_SEP}vision"]


def test_the_sensor_features_of_a_repeated_frame_against_numpy():
    """A window whose frames 4 and 5 repeat frame 3 (two missing images): intervals 3 and 4 are marked
    repeated, interval 5 (frame 5 → the delivered frame 6) catches up two, their energy is log δ exactly,
    every other energy is log(mean (I_{t+1} − I_t)² + δ) computed by numpy, and every interval of the window
    reads its two repeats as log 3; a second window of the batch, with no repeat, reads log 1 = 0."""
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(2, 11, 3, 8, 12, generator=gen) - 0.5
    images[0, 4] = images[0, 3]
    images[0, 5] = images[0, 3]
    features = camera_features(images).double().numpy()
    f = features[0]
    x = images[0].double().numpy()
    d = ((x[1:] - x[:-1]) ** 2).mean((1, 2, 3))
    assert f[:, 0].tolist() == [0, 0, 0, 1, 1, 0, 0, 0, 0, 0]
    assert f[:, 1].tolist() == [0, 0, 0, 0, 0, 2, 0, 0, 0, 0]
    assert f[3, 2] == f[4, 2] == pytest.approx(math.log(SENSOR_FLOOR))
    np.testing.assert_allclose(f[:, 2], np.log(d + SENSOR_FLOOR), rtol=1e-5)
    np.testing.assert_allclose(f[:, 3], np.full(10, math.log(3)), rtol=1e-6)
    assert features[1, :, 3].tolist() == [0.0] * 10 and features[1, :, 0].sum() == 0


def test_the_gyroscope_agreement_feature_against_numpy():
    """The fifth sensor feature is ``log(|μ_yaw − ψ_gyro| + δ)`` with ψ_gyro = −mean_k ω_z,k · 0.1 s (ω the
    input over GYRO_SCALE = 10), computed by numpy; the first four are :func:`camera_features`."""
    gen = torch.Generator().manual_seed(4)
    images = torch.rand(2, 6, 3, 8, 12, generator=gen) - 0.5
    imu = torch.randn(2, 5, 10, 6, generator=gen)
    poses = 0.01 * torch.randn(2, 5, 6, generator=gen)
    f = sensor_features(images, imu, poses).double().numpy()
    assert f.shape == (2, 5, 5)
    np.testing.assert_allclose(f[..., :4], camera_features(images).double().numpy())
    psi = -imu[..., 5].double().numpy().mean(-1) / 10.0 * 0.1
    np.testing.assert_allclose(gyroscope_yaw(imu).double().numpy(), psi, rtol=1e-5)
    np.testing.assert_allclose(f[..., 4], np.log(np.abs(poses[..., 4].double().numpy() - psi) + AGREEMENT_FLOOR),
                               rtol=1e-5)


def test_the_repeated_frame_feature_is_the_missing_image_hit_mask():
    """Through ``degrade``: over a whole sequence, interval t is marked repeated exactly where frame t+1 was a
    missing image (no two frames of the random sequence are equal)."""
    seq = sequence("07", f=80, seed=3)
    degraded, hits = degrade_sequence(seq, Degradation(missing_images=0.3), 0)
    assert hits.missing_images.sum() >= 5
    f = camera_features((degraded.images.float() / 255 - 0.5)[None])[0]
    torch.testing.assert_close(f[:, 0].bool(), hits.missing_images[1:])


def test_the_floor_the_leave_one_sequence_out_fit_picks_is_the_true_one():
    """Synthetic truth: r = (|μ| + ε*)·0.1·N(0, 1) with ε* = 0.1·mean|μ| and |μ| log-uniform over three decades:
    log r² is linear in log(|μ| + ε*) only at the floor fraction 0.1, which the fit picks over 0.001."""
    gen = torch.Generator().manual_seed(0)
    n = 3000
    mu = 10.0 ** (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 3 - 3)
    floor = 0.1 * mu.mean(0)
    r = (mu + floor) * 0.1 * torch.randn(n, 6, generator=gen, dtype=torch.float64)
    got, gain, _, chosen = fit_motion_noise(mu, r ** 2, torch.arange(n) % 3, fractions=(1e-3, 0.1))
    assert chosen["floor_fraction"] == 0.1
    torch.testing.assert_close(got, floor)
    torch.testing.assert_close(gain, 2.0 * torch.eye(6, dtype=torch.float64), rtol=0, atol=0.15)


def test_a_noise_that_quadruples_on_repeated_frames_is_recovered_from_the_sensor_feature():
    """Synthetic truth: output 2's variance is 4× on repeated frames, the others ignore them; the motion
    carries nothing. The fitted log-variance rises by log 4 on output 2 and not on the others."""
    gen = torch.Generator().manual_seed(1)
    n = 4000
    mu = 10.0 ** (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 2 - 2)
    repeated = (torch.rand(n, generator=gen) < 0.15).double()
    sensors = torch.stack([repeated, torch.zeros(n, dtype=torch.float64), torch.randn(n, generator=gen).double()], 1)
    scale = torch.ones(n, 6, dtype=torch.float64) * 0.01
    scale[:, 2] *= 1 + repeated  # std ×2: variance ×4
    r = scale * torch.randn(n, 6, generator=gen, dtype=torch.float64)
    floor, gain, constant, chosen = fit_motion_noise(mu, r ** 2, torch.arange(n) % 4, fractions=(0.1,),
                                                     sensors=sensors)
    assert gain.shape == (6, 9)
    assert len(chosen["sensor_penalties"]) == 6 and chosen["sensor_penalties"][2] <= 0.1
    rise = gain[:, 6]  # d s / d repeated
    assert rise[2] == pytest.approx(math.log(4), abs=0.25)
    assert rise[[0, 1, 3, 4, 5]].abs().max() < 0.2


def test_a_noise_that_grows_with_the_windows_repeats_on_every_interval_is_recovered_from_the_window_count():
    """Synthetic truth, through :func:`sensor_features` of image windows: in a window with k repeated
    frames every interval's variance on output 2 is (1 + k)^0.7, delivered or not, the other outputs
    ignore them. The fitted gain on log(1 + k) is 0.7 on output 2 (not carried by the repeated-frame
    column, which marks only the k repeated intervals) and near 0 elsewhere."""
    gen = torch.Generator().manual_seed(3)
    windows, t = 400, 10
    images = torch.rand(windows, t + 1, 3, 4, 6, generator=gen) - 0.5
    counts = torch.randint(0, 7, (windows,), generator=gen)
    for w, k in enumerate(counts.tolist()):
        start = int(torch.randint(1, t + 1 - k, (1,), generator=gen)) if k else 0
        for j in range(start, start + k):
            images[w, j + 1] = images[w, j]  # frame j+1 repeats frame j: interval j repeated
    sensors = camera_features(images).flatten(0, 1).double()
    assert sensors[:, 0].view(windows, t).sum(1).tolist() == counts.double().tolist()
    n = windows * t
    mu = 10.0 ** (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 2 - 2)
    log_var = torch.zeros(n, 6, dtype=torch.float64)
    log_var[:, 2] = 0.7 * torch.log1p(counts.double()).repeat_interleave(t)
    r = 0.01 * (log_var / 2).exp() * torch.randn(n, 6, generator=gen, dtype=torch.float64)
    _, gain, _, _ = fit_motion_noise(mu, r ** 2, torch.arange(n) // (n // 4), fractions=(0.1,), sensors=sensors)
    assert gain.shape == (6, 10)
    assert float(gain[2, 9]) == pytest.approx(0.7, abs=0.15)
    assert float(gain[2, 6].abs()) < 0.2
    assert gain[[0, 1, 3, 4, 5], 9].abs().max() < 0.15


def test_the_sensor_gains_have_their_own_penalty_so_overfitting_motion_gains_do_not_erase_them():
    """Synthetic truth: the variance is 4× on repeated frames; the log-motion features carry a relation that
    flips sign from one sequence to the next (the fit cannot carry it to a held-out sequence). One shared
    penalty must be strong to stop the motion gains, which also flattens the repeated-frame gain; with a
    penalty of their own the sensor gains keep it (log 4), and the motion gains are shrunk."""
    gen = torch.Generator().manual_seed(2)
    n, groups = 3000, torch.arange(3000) // 500
    mu = 10.0 ** (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 2 - 2)
    repeated = (torch.rand(n, generator=gen) < 0.15).double()
    sensors = torch.stack([repeated, torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)], 1)
    sign = torch.where(groups % 2 == 0, 1.0, -1.0).double()
    log_motion = torch.log(mu + 0.1 * mu.mean(0))
    s_true = sign[:, None] * 1.5 * (log_motion - log_motion.mean(0)) + math.log(4) * repeated[:, None]
    r = 0.01 * (s_true / 2).exp() * torch.randn(n, 6, generator=gen, dtype=torch.float64)
    _, gain, _, chosen = fit_motion_noise(mu, r ** 2, groups, fractions=(0.1,), sensors=sensors)
    assert float(gain[:, 6].mean()) == pytest.approx(math.log(4), abs=0.25) and float(gain[:, 6].min()) > 0.8
    assert min(chosen["penalties"]) > max(chosen["sensor_penalties"])


def test_own_axis_motion_is_chosen_where_cross_axis_gains_do_not_carry_and_all_where_they_do():
    """Synthetic truth: output 0's log-variance is 2 log|μ_0| plus a cross-axis term on log|μ_1| whose sign
    flips from one sequence to the next (it cannot carry to a held-out sequence), so leave-one-sequence-out
    keeps output 0 on its own axis; output 3's variance really grows with |μ_4| (the same in every sequence),
    so it reads all axes, and its gain on log|μ_4| is the true 2. The penalty matrix leaves out exactly the
    five cross-axis gains."""
    gen = torch.Generator().manual_seed(2)
    n, groups = 4000, torch.arange(4000) % 4
    mu = 10.0 ** (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 3 - 3)
    sign = torch.where(groups % 2 == 0, 1.0, -1.0).double()
    log_var = torch.zeros(n, 6, dtype=torch.float64)
    log_var[:, 0] = 2 * mu[:, 0].log() + 2.5 * sign * (mu[:, 1].log() - mu[:, 1].log().mean())
    log_var[:, 3] = 2 * mu[:, 4].log()
    r = (log_var / 2).exp() * torch.randn(n, 6, generator=gen, dtype=torch.float64)
    floor, gain, _, chosen = fit_motion_noise(mu, r ** 2, groups, fractions=(1e-3,))
    assert chosen["motion_inputs"][0] == "own" and chosen["motion_inputs"][3] == "all"
    assert gain[0, 1:6].abs().max() == 0.0  # left out, not merely small
    assert gain[0, 0] == pytest.approx(2.0, abs=0.15)
    assert gain[3, 4] == pytest.approx(2.0, abs=0.15)
    rho = penalty_matrix(0.1, 1.0, 3, 6, True, torch.float64)
    assert rho.shape == (9, 6) and torch.isinf(rho).sum() == 30
    assert torch.isfinite(rho[:6].diagonal()).all() and (rho[6:] == 1.0).all()


def test_a_second_sensor_group_gets_its_own_penalty_and_leaves_the_first_groups_choice_unchanged():
    """Synthetic truth: output 2's variance is 4× on repeated frames (a camera feature), output 4's log-variance
    is 1.0 × a fifth feature g (the gyroscope agreement's place), the rest is noise. With ``sensor_groups=(4,
    1)`` the first group's penalties are those of the fit without g, and the fit recovers both gains: log 4
    on output 2's repeated-frame column and 1.0 on output 4's g, near 0 on the other outputs' g."""
    gen = torch.Generator().manual_seed(5)
    n = 4000
    mu = 10.0 ** (torch.rand(n, 6, generator=gen, dtype=torch.float64) * 2 - 2)
    repeated = (torch.rand(n, generator=gen) < 0.15).double()
    camera = torch.stack([repeated, torch.zeros(n, dtype=torch.float64), torch.randn(n, generator=gen).double(),
                          torch.zeros(n, dtype=torch.float64)], 1)
    g = torch.randn(n, generator=gen, dtype=torch.float64)
    log_var = torch.zeros(n, 6, dtype=torch.float64)
    log_var[:, 2] = math.log(4) * repeated
    log_var[:, 4] = 1.0 * g
    r = 0.01 * (log_var / 2).exp() * torch.randn(n, 6, generator=gen, dtype=torch.float64)
    groups = torch.arange(n) % 4
    _, _, _, alone = fit_motion_noise(mu, r ** 2, groups, fractions=(0.1,), sensors=camera)
    _, gain, _, chosen = fit_motion_noise(mu, r ** 2, groups, fractions=(0.1,),
                                          sensors=torch.cat([camera, g[:, None]], 1), sensor_groups=(4, 1))
    assert chosen["sensor_penalties"] == alone["sensor_penalties"]
    assert chosen["penalties"] == alone["penalties"]
    assert [p[0] for p in chosen["sensor_group_penalties"]] == alone["sensor_penalties"]
    assert gain.shape == (6, 11)
    assert float(gain[2, 6]) == pytest.approx(math.log(4), abs=0.25)
    assert float(gain[4, 10]) == pytest.approx(1.0, abs=0.15)
    assert gain[[0, 1, 2, 3, 5], 10].abs().max() < 0.15
    with pytest.raises(ValueError, match="sensor_groups"):
        fit_motion_noise(mu, r ** 2, groups, fractions=(0.1,), sensors=camera, sensor_groups=(3, 2))
