"""End to end: ``demo --quick`` writes the table, every figure, the sweep and the report, each figure of the
report the one its JSON holds; a trained tiny MHA model beats the constant-velocity reference on the synthetic
test sequences."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    if os.environ.get("VIO_QUICK_DEMO"):  # a finished `demo --quick --out DIR` of this code, checked instead
        return Path(os.environ["VIO_QUICK_DEMO"])
    out = tmp_path_factory.mktemp("demo")
    subprocess.run([sys.executable, "-m", "examples.vio_mha", "demo", "--quick", "--quiet", "--out", str(out)],
                   cwd=ROOT, check=True, timeout=900)
    return out


@pytest.mark.slow
def test_quick_demo_writes_table_figures_and_report(demo):
    from examples.vio_mha.laplace_step import uncertainty_markdown
    from examples.vio_mha.sweep import sweep_markdown

    for name in ("table.md", "table.csv", "results.json", "report.md", "checkpoints/training.png", "timings.json",
                 "uncertainty/main/uncertainty.json", "uncertainty/main/calibration.png",
                 "uncertainty/main/uncertainty_vs_error.png", "uncertainty/main/posterior.pt",
                 "uncertainty/paper/uncertainty.json", "checkpoints/mha.pt", "checkpoints/mha_nll.pt",
                 "checkpoints/mha_nominal.pt", "sweep/sweep.json", "sweep/sweep.png"):
        assert (demo / name).is_file(), name
    report = (demo / "report.md").read_text()
    for image in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report):
        assert (demo / image).is_file(), image
    assert len(re.findall(r"trajectories_\d\d\.png", report)) == 4
    assert "sweep/sweep.png" in report and "sweep/fig5_main.png" in report
    for name in ("main", "paper"):  # the report prints what the JSON holds
        saved = json.loads((demo / "uncertainty" / name / "uncertainty.json").read_text())
        assert uncertainty_markdown(saved) in report
        kept = all(np.isclose(saved["default"][k], saved["tuned"][k], rtol=1e-9) for k in ("N", "prior_precision"))
        assert ("the fit's starting point: no candidate scored better" in uncertainty_markdown(saved)) == kept
    assert sweep_markdown(json.loads((demo / "sweep" / "sweep.json").read_text())) in report
    table = (demo / "table.md").read_text()
    for model in ("DeepVO", "VINet", "VIO Soft", "MHA", "MHA (NLL)", "constant velocity"):
        assert model in table
    deepvo = next(line for line in table.splitlines() if line.startswith("| DeepVO"))
    assert deepvo.split("|")[6].strip() == "N/A"  # inertial t_rel: DeepVO sees no IMU


@pytest.mark.slow
def test_quick_demo_summaries_are_ratios_of_the_same_intervals_and_the_paper_s_is_epistemic(demo):
    from examples.vio_mha.laplace_step import CONDITIONS

    main = json.loads((demo / "uncertainty" / "main" / "uncertainty.json").read_text())
    paper = json.loads((demo / "uncertainty" / "paper" / "uncertainty.json").read_text())
    assert main["config"]["model"] == "mha_nll" and main["likelihood"] == "HeteroscedasticGaussianLikelihood"
    assert paper["config"]["checkpoint"] == "mha_nominal"
    assert paper["config"]["training"] == "nominal" and paper["config"]["noise"] == "none"
    for report in (main, paper):
        assert set(report["summary"]) == set(CONDITIONS)
        for s in report["summary"].values():
            assert set(s["band_coverage"]) == {"04", "06", "07", "10"}
            assert set(s["band_coverage_expected"]) == {"04", "06", "07", "10"}
            assert all(0 <= q[0] <= q[1] <= q[2] <= 1 for q in s["band_coverage_expected"].values())
        for name, s in report["summary"].items():
            if name == "nominal":
                continue
            base = s["nominal_on_hits"]
            assert base["intervals"] == s["intervals"]
            np.testing.assert_allclose(s["std_ratio"], np.divide(s["rms_std"], base["rms_std"]), rtol=1e-9)
            np.testing.assert_allclose(s["error_ratio"], np.divide(s["rms_error"], base["rms_error"]), rtol=1e-9)
            np.testing.assert_allclose(s["epistemic_std_ratio"],
                                       np.divide(s["rms_epistemic_std"], base["rms_epistemic_std"]), rtol=1e-9)
            np.testing.assert_allclose(s["nominal_z_rms"], base["z_rms"], rtol=1e-9)
    for s in paper["summary"].values():  # epistemic only: the predictive std is the epistemic one
        np.testing.assert_allclose(s["rms_std"], s["rms_epistemic_std"], rtol=1e-9)
    for s in main["summary"].values():  # the network's noise is added
        assert all(a > b for a, b in zip(s["rms_std"], s["rms_epistemic_std"]))


@pytest.mark.slow
def test_quick_demo_sweep_holds_the_reduced_cells_and_its_checks(demo):
    from examples.vio_mha.sweep import DEMO_SWEEP, sweep_checks

    sweep = json.loads((demo / "sweep" / "sweep.json").read_text())
    cells = sweep["cells"]
    for conf in ("main", "paper"):
        for name, severities in DEMO_SWEEP.items():
            mine = [c for c in cells if c["configuration"] == conf and c["corruption"] == name]
            assert len(mine) == 6 * len(severities)
    assert sweep["checks"] == sweep_checks(cells)
    main = [c for c in cells if c["configuration"] == "main" and c["intervals"] >= sweep["min_intervals"]]
    assert sweep["checks"]["main"]["z_rms_outside"] == sum(not 0.8 <= c["z_rms"] <= 1.25 for c in main)


@pytest.mark.slow
def test_trained_mha_beats_constant_velocity(demo):
    results = json.loads((demo / "results.json").read_text())
    mha = results["mha"]["nominal"]["pooled"]
    cv = results["constant velocity"]["nominal"]["pooled"]
    assert mha["segments"] > 0
    assert mha["t_rel"] < cv["t_rel"] and mha["r_rel"] < cv["r_rel"]
