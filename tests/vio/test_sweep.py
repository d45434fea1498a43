"""The severity sweep on a small world: its cells against numpy, its checks, its severities, and the wiring of
each corruption's hit mask into the uncertainty step."""

import json
from dataclasses import fields, replace

import numpy as np
import pytest
import torch
from torch.func import functional_call

import laplace_toolkit as lt
from examples.vio_mha.data.degrade import CORRUPTIONS, SWEEP, Degradation, degrade_split, degrade_with
from examples.vio_mha.evaluate import window_batches
from examples.vio_mha.laplace_step import MAIN, PAPER, condition_items, sample_conditions
from examples.vio_mha.models import TINY, build_model
from examples.vio_mha.pipeline import Data
from examples.vio_mha.sweep import (
    FULL_SWEEP_SAMPLES,
    parse_sets,
    run_sweep,
    sweep_cells,
    sweep_checks,
    with_sweep_samples,
)
from examples.vio_mha.train import eval_loader
from examples.vio_mha.uncertainty import NoiseCorrelation

from .test_train import sequence

pytestmark = pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")


@pytest.fixture(scope="module")
def world():
    torch.manual_seed(0)
    seqs = {"00": sequence("00", f=41, seed=1), "01": sequence("01", f=21, seed=2)}
    data = Data(train=seqs, val=seqs, test=seqs, motion=torch.zeros(6))
    model = build_model("mha_nll", TINY).eval()
    post = lt.fit_laplace(model, eval_loader(seqs, 10), likelihood=lt.HeteroscedasticGaussianLikelihood(),
                          structure="diag", progress=False)
    post.scale, post.prior_precision = 1e3, 1e4
    return data, model, post, replace(MAIN, samples=3)


@torch.no_grad()
def sampled_outputs(post, model, seq, samples, window=10):
    """Raw outputs (S, F−1, 12) of ``seq`` under ``post.sample(samples, seed=0)``, one parameter set at a time."""
    batches = list(window_batches(seq, window, 16))
    return torch.stack([torch.cat([functional_call(model, p, x).flatten(0, 1) for x, _, _ in batches])
                        for p in post.sample(samples, seed=0)])


def _moments(post, model, seqs, hits, samples):
    outs = [sampled_outputs(post, model, s, samples).double().numpy()[:, hits[n].numpy()] for n, s in seqs.items()]
    o = np.concatenate(outs, 1)
    mean, epi = o[..., :6].mean(0), o[..., :6].var(0, ddof=1)
    return mean, epi + np.exp(o[..., 6:]).mean(0), epi


def test_the_sweep_cells_are_the_root_mean_square_ratios_computed_by_numpy(world, tmp_path):
    data, model, post, config = world
    bursts = (3, 10)
    report = run_sweep(data, [(config, model, post)], tmp_path, severities={"missing_images": bursts}, progress=False)
    assert (tmp_path / "sweep.png").is_file() and json.loads((tmp_path / "sweep.json").read_text()) == report
    cells = report["cells"]
    assert len(cells) == 6 * len(bursts)
    for burst in bursts:
        degraded, found = degrade_with(data.test, SWEEP["missing_images"].at(burst), "missing_images")
        hits = {n: h.interval("missing_images") for n, h in found.items()}
        y = np.concatenate([data.test[n].targets.double().numpy()[hits[n].numpy()] for n in data.test])
        dm, dv, de = _moments(post, model, degraded, hits, 3)
        nm, nv, ne = _moments(post, model, data.test, hits, 3)
        mine = [c for c in cells if c["severity"] == {"missing_burst": burst}]
        assert [c["output"] for c in mine] == ["tx", "ty", "tz", "rx (pitch)", "ry (yaw)", "rz (roll)"]
        assert all(c["intervals"] == int(sum(h.sum() for h in hits.values())) for c in mine)

        def rms(x):
            return np.sqrt((x ** 2).mean(0))

        np.testing.assert_allclose([c["error_ratio"] for c in mine], rms(dm - y) / rms(nm - y), rtol=1e-4)
        np.testing.assert_allclose([c["std_ratio"] for c in mine], np.sqrt(dv.mean(0) / nv.mean(0)), rtol=1e-4)
        np.testing.assert_allclose([c["epistemic_std_ratio"] for c in mine], np.sqrt(de.mean(0) / ne.mean(0)),
                                   rtol=1e-3)
        np.testing.assert_allclose([c["z_rms"] for c in mine], np.sqrt(((dm - y) ** 2 / dv).mean(0)), rtol=1e-4)


def test_the_sweep_re_uses_nominal_items_that_hold_as_many_samples_as_it_draws(world, tmp_path):
    data, model, post, config = world
    severities = {"missing_images": (3,)}
    fresh = run_sweep(data, [(config, model, post)], tmp_path / "fresh", severities=severities, progress=False)
    hits = {n: torch.ones(s.frames - 1, dtype=torch.bool) for n, s in data.test.items()}
    items = condition_items(post, model, config, data.test, hits, "nominal")
    reused = run_sweep(data, [(config, model, post)], tmp_path / "reused", severities=severities, progress=False,
                       nominal_items={config.name: items})
    assert reused["cells"] == fresh["cells"]
    # the given items are what the cells are taken against: a perturbed copy moves every error ratio
    shifted = [replace(u, samples=lt.SampledOutputs(u.samples.mean + 0.01, u.samples.noise_variance)) for u in items]
    moved = run_sweep(data, [(config, model, post)], tmp_path / "moved", severities=severities, progress=False,
                      nominal_items={config.name: shifted})
    assert all(a["error_ratio"] != b["error_ratio"] for a, b in zip(moved["cells"], fresh["cells"]))
    # items of another sample count are not re-used: the sweep samples its own
    other = condition_items(post, model, config, data.test, hits, "nominal", samples=5)
    again = run_sweep(data, [(config, model, post)], tmp_path / "again", severities=severities, progress=False,
                      nominal_items={config.name: other})
    assert again["cells"] == fresh["cells"]


def test_the_full_sweep_draws_the_paper_s_experiment_at_the_paper_s_thirty_samples(world, tmp_path):
    data, model, post, config = world
    assert FULL_SWEEP_SAMPLES == {"paper": 30}
    runs = with_sweep_samples([(config, model, post), (replace(PAPER, samples=10), model, post)])
    assert [c.samples for c, _, _ in runs] == [config.samples, 30]
    assert runs[0][0] == config and runs[1][0] == replace(PAPER, samples=30)
    # the sweep draws each configuration's own count and says so
    two = with_sweep_samples([(config, model, post)], {config.name: 2})
    report = run_sweep(data, two, tmp_path, severities={"missing_images": (3,)}, progress=False)
    assert report["samples"] == {config.name: 2}
    three = run_sweep(data, [(config, model, post)], tmp_path / "three", severities={"missing_images": (3,)},
                      progress=False)
    assert three["samples"] == {config.name: 3}
    assert all(a["std_ratio"] != b["std_ratio"] for a, b in zip(report["cells"], three["cells"]))


def test_each_corruption_s_hit_mask_is_what_the_uncertainty_step_summarises(world):
    """Per vision corruption the items carry ``Hits.interval`` of that corruption and the outputs of the
    *degraded* sequences; the epistemic-only configuration's variance is the epistemic one."""
    data, model, post, config = world
    per = sample_conditions(data, model, post, replace(config, conditions=("nominal", *CORRUPTIONS)))
    for name in CORRUPTIONS:
        degraded, found = degrade_split(data.test, name)
        for u in per[name]:
            torch.testing.assert_close(u.hits, found[u.name].interval(name))
            raw = sampled_outputs(post, model, degraded[u.name], 3)
            torch.testing.assert_close(u.samples.mean, raw[..., :6])
            torch.testing.assert_close(u.samples.noise_variance, raw[..., 6:].exp())
        pooled = torch.cat([u.hits for u in per[name]])
        assert pooled.any() and not pooled.all()
    assert all(u.hits.all() for u in per["nominal"])
    paper = condition_items(post, model, replace(PAPER, samples=3), data.test,
                            {n: torch.ones(s.frames - 1, dtype=torch.bool) for n, s in data.test.items()}, "nominal")
    torch.testing.assert_close(paper[0].variance, paper[0].epistemic)


def test_every_corruption_sweeps_three_severities_of_one_degradation_field_from_today_s():
    names = {f.name for f in fields(Degradation)}
    assert set(SWEEP) == {"occlusion", "noise_blur", "missing_images", "gyro_bias", "accel_noise", "missing_imu"}
    for name, c in SWEEP.items():
        assert c.field in names and len(c.severities) >= 3
        assert c.severities[0] == getattr(Degradation(), c.field)  # today's severity first
        assert list(c.severities) == sorted(c.severities)
    assert len(sweep_cells()) == sum(len(c.severities) for c in SWEEP.values())
    (name, d, severity), = sweep_cells("occlusion", parse_sets(["occlusion_side=250", "occlusion_burst=7"]))
    assert d == replace(SWEEP["occlusion"].base, occlusion_side=250.0, occlusion_burst=7)
    assert severity == {"occlusion_side": 250.0, "occlusion_burst": 7}
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        parse_sets(["fog=1"])
    with pytest.raises(ValueError, match="unknown corruption"):
        sweep_cells("fog")


def test_the_sweep_checks_on_hand_made_cells():
    def cell(conf, corruption, e, s, z, n=200, epi=None):
        return {"configuration": conf, "corruption": corruption, "error_ratio": e, "std_ratio": s, "z_rms": z,
                "intervals": n, "epistemic_std_ratio": s if epi is None else epi}

    cells = [cell("main", "occlusion", 1.0, 1.2, 0.9), cell("main", "gyro_bias", 1.5, 1.0, 1.3),
             cell("main", "missing_images", 2.0, 1.6, 1.0), cell("main", "occlusion", 3.0, 0.1, 5.0, n=10),
             cell("paper", "occlusion", 1.0, 1.0, 1.0, epi=1.0), cell("paper", "noise_blur", 1.3, 1.0, 1.0, epi=1.1),
             cell("paper", "missing_images", 1.1, 1.0, 1.0, epi=1.05),
             cell("paper", "gyro_bias", 9.0, 0.0, 1.0, epi=0.1)]
    checks = sweep_checks(cells)
    assert checks["main"] == {"cells": 3, "z_rms_min": 0.9, "z_rms_max": 1.3, "z_rms_outside": 1, "tracking_cells": 2,
                              "tracking_missed": 1, "false_alarm_cells": 1, "false_alarms": 1}
    assert checks["paper"]["vision_cells"] == 3 and checks["paper"]["spearman_epistemic_vs_error"] == pytest.approx(1.0)
    assert checks["paper"]["min_epistemic_ratio_there"] == 1.1


def test_the_paths_noise_correlation_is_fitted_on_the_validation_windows_the_configuration_holds(world, monkeypatch):
    from examples.vio_mha import laplace_step

    data, model, post, config = world
    seen = []
    monkeypatch.setattr(laplace_step, "fit_noise_correlation",
                        lambda z: seen.append(z) or NoiseCorrelation.independent())
    laplace_step.noise_correlation(model, post, data, config)
    laplace_step.noise_correlation(model, post, data, replace(config, training="nominal"))
    paper = laplace_step.noise_correlation(model, post, data, PAPER)
    assert not paper.rho.any() and not paper.bias.any()
    assert len(seen) == 2  # the epistemic-only configuration fits nothing
    for z_list, sequences in zip(seen, (data.mixed("val"), data.val)):
        assert len(z_list) == len(sequences)
        for z, seq in zip(z_list, sequences.values()):
            with torch.no_grad():
                out = torch.cat([model(i, u).flatten(0, 1) for (i, u), _, _ in window_batches(seq, 10, 16)])
            o, y = out.double().numpy(), seq.targets.double().numpy()
            expected = (o[:, :6] - y) / np.exp(o[:, 6:] / 2)  # the model's own noise e^s, no likelihood noise
            np.testing.assert_allclose(z.double().numpy(), expected, rtol=1e-4, atol=1e-5)
    # the mixed copies hold degraded windows, so the two fits read different residuals
    assert len(seen[0]) == 4 * len(seen[1])
