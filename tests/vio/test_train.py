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


def test_a_trained_variance_network_gets_its_noise_head_fitted_once_and_saved(tmp_path):
    from examples.vio_mha.noise_head import NOISE_INPUTS
    from examples.vio_mha.train import load_model

    data = _two_sequences()
    config = TrainConfig(epochs=1, batch_size=4)
    model, history = train_model("mha_nll", data, data, "tiny", config, tmp_path / "m.pt", progress=False)
    assert len(history["noise_head"]["penalties"]) == 6 and history["noise_head"]["inputs"] == NOISE_INPUTS
    assert model.noise_gain.abs().sum() > 0  # the fit set the motion gain
    loaded = load_model(tmp_path / "m.pt")
    for name in ("noise_gain", "noise_floor", "sensor_gain", "head.weight", "head.bias"):
        torch.testing.assert_close(loaded.get_buffer(name) if name.startswith(("noise", "sensor")) else
                                   loaded.get_parameter(name),
                                   model.get_buffer(name) if name.startswith(("noise", "sensor")) else
                                   model.get_parameter(name))
    # a finished run returns what it saved, not a new fit: a gain written into the checkpoint survives
    state = torch.load(tmp_path / "m.pt", weights_only=False)
    state["best"]["noise_gain"] = state["best"]["noise_gain"] * 2.0 + 0.5
    torch.save(state, tmp_path / "m.pt")
    again, _ = train_model("mha_nll", data, data, "tiny", config, tmp_path / "m.pt", progress=False)
    torch.testing.assert_close(again.noise_gain, model.noise_gain * 2.0 + 0.5)
    # a checkpoint whose noise head read less than NOISE_INPUTS is refitted: the fit's own gain comes back
    state["history"]["noise_head"]["inputs"] = "motion"
    torch.save(state, tmp_path / "m.pt")
    refit, _ = train_model("mha_nll", data, data, "tiny", config, tmp_path / "m.pt", progress=False)
    torch.testing.assert_close(refit.noise_gain, model.noise_gain)


def test_a_sensor_gain_saved_with_fewer_features_loads_with_zero_gains_on_the_new_ones():
    """A checkpoint whose ``sensor_gain`` has one column fewer (written before the window's repeat count)
    gives the same log-variances as the old network: its three gains, and zero on the fourth feature."""
    from examples.vio_mha.models.networks import sensor_features
    from examples.vio_mha.train import load_weights

    torch.manual_seed(0)
    model = build_model("mha_nll", TINY).eval()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    old_gain = torch.randn(6, model.sensor_gain.shape[1] - 1)
    state["sensor_gain"] = old_gain
    load_weights(model, state)
    torch.testing.assert_close(model.sensor_gain[:, :-1], old_gain)
    assert model.sensor_gain[:, -1].abs().sum() == 0
    images, imu = torch.rand(1, 6, 3, *TINY.image_size) - 0.5, torch.randn(1, 5, 10, 6)
    images[0, 2] = images[0, 1]
    with torch.no_grad():
        raw = model.head(model.core(model.fused_features(images, imu))[0]) * model.output_scale + model.output_offset
        motion = torch.log(raw[..., :6].abs() + model.noise_floor)
        sensors = sensor_features(images, imu, raw[..., :6])
        old_s = raw[..., 6:] + motion @ model.noise_gain.T + sensors[..., :-1] @ old_gain.T
        torch.testing.assert_close(model(images, imu)[..., 6:], old_s)
    with pytest.raises(RuntimeError, match="does not fit"):
        load_weights(model, {**state, "sensor_gain": torch.zeros(6, 9)})


def test_a_checkpoint_from_before_the_motion_noise_loads_unchanged_and_is_refitted_on_resume(tmp_path):
    from examples.vio_mha.train import load_model

    data = _two_sequences()
    config = TrainConfig(epochs=1, batch_size=4)
    model, history = train_model("mha_nll", data, data, "tiny", config, tmp_path / "m.pt", progress=False)
    state = torch.load(tmp_path / "m.pt", weights_only=False)
    for key in ("best", "last"):  # as 0.x wrote it: no noise buffers, the penalties under their old name
        state[key] = {k: v for k, v in state[key].items() if not k.startswith(("noise_", "sensor_"))}
    state["history"]["noise_head_penalties"] = state["history"].pop("noise_head")["penalties"]
    torch.save(state, tmp_path / "old.pt")
    old = load_model(tmp_path / "old.pt")
    assert old.noise_gain.abs().sum() == 0  # the old network: its head rows alone
    images, imu = torch.rand(1, 4, 3, *TINY.image_size) - 0.5, torch.randn(1, 3, 10, 6)
    with torch.no_grad():
        expected = old.head(old.core(old.fused_features(images, imu))[0]) * old.output_scale + old.output_offset
        torch.testing.assert_close(old(images, imu), expected)
    again, again_history = train_model("mha_nll", data, data, "tiny", config, tmp_path / "old.pt", progress=False)
    assert "noise_head" in again_history
    torch.testing.assert_close(again.noise_gain, model.noise_gain)
    bad = {**state["best"], "extra.weight": torch.zeros(1)}
    with pytest.raises(RuntimeError, match="does not fit"):
        from examples.vio_mha.train import load_weights
        load_weights(build_model("mha_nll", TINY), bad)
