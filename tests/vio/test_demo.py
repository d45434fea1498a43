"""End to end: ``demo --quick`` writes the table, every figure and the report; a trained tiny MHA model
beats the constant-velocity reference on the synthetic test sequences."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    subprocess.run([sys.executable, "-m", "examples.vio_mha", "demo", "--quick", "--quiet", "--out", str(out)],
                   cwd=ROOT, check=True, timeout=600)
    return out


@pytest.mark.slow
def test_quick_demo_writes_table_figures_and_report(demo):
    for name in ("table.md", "table.csv", "results.json", "report.md", "checkpoints/training.png", "timings.json",
                 "uncertainty/uncertainty.json", "uncertainty/calibration.png", "uncertainty/uncertainty_vs_error.png",
                 "uncertainty/posterior.pt", "uncertainty/paper/uncertainty.json", "checkpoints/mha.pt",
                 "checkpoints/mha_nll.pt"):
        assert (demo / name).is_file(), name
    report = (demo / "report.md").read_text()
    for image in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report):
        assert (demo / image).is_file(), image
    assert len(re.findall(r"trajectories_\d\d\.png", report)) == 4
    table = (demo / "table.md").read_text()
    for model in ("DeepVO", "VINet", "VIO Soft", "MHA", "MHA (NLL)", "constant velocity"):
        assert model in table
    deepvo = next(line for line in table.splitlines() if line.startswith("| DeepVO"))
    assert deepvo.split("|")[6].strip() == "N/A"  # inertial t_rel: DeepVO sees no IMU


@pytest.mark.slow
def test_quick_demo_uncertainty_json_holds_the_summary(demo):
    import math

    from examples.vio_mha.laplace_step import CONDITIONS

    main = json.loads((demo / "uncertainty" / "uncertainty.json").read_text())
    paper = json.loads((demo / "uncertainty" / "paper" / "uncertainty.json").read_text())
    assert main["config"]["model"] == "mha_nll" and main["likelihood"] == "HeteroscedasticGaussianLikelihood"
    assert paper["config"]["model"] == "mha" and paper["config"]["objective"] == "nll"
    for report in (main, paper):
        assert report["num_params"] > 0 and len(report["labels"]) == 6
        assert set(report["summary"]) == set(CONDITIONS) and report["config"]["degraded"] == "vision"
        nominal = report["summary"]["nominal"]
        for name, summary in report["summary"].items():
            assert len(summary["spearman"]) == len(summary["mean_std"]) == 6
            assert all(s > 0 for s in summary["mean_std"])
            assert all(-1 <= r <= 1 for r in summary["spearman"])
            assert math.isfinite(summary["nll"]) and 0 <= summary["miscalibration"] <= 0.5
            assert summary["end_position_std"] > 0
            assert 0 < summary["intervals"] <= nominal["intervals"]
            if name != "nominal":  # the ratio is this condition's std over nominal's on the same intervals
                base = summary["nominal_on_hits"]["mean_std"]
                for r, s, b in zip(summary["std_ratio"], summary["mean_std"], base):
                    assert r == pytest.approx(s / b, rel=1e-6)


@pytest.mark.slow
def test_trained_mha_beats_constant_velocity(demo):
    results = json.loads((demo / "results.json").read_text())
    mha = results["mha"]["nominal"]["pooled"]
    cv = results["constant velocity"]["nominal"]["pooled"]
    assert mha["segments"] > 0
    assert mha["t_rel"] < cv["t_rel"] and mha["r_rel"] < cv["r_rel"]
