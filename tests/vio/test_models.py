"""The paper's parameter table, exactly; the tiny preset; FlowNet checkpoint loading."""

import subprocess
import sys

import pytest
import torch

from examples.vio_mha.models import (
    TINY,
    FlowNetEncoder,
    IMUEncoder,
    build_model,
    count_parameters,
    get_preset,
    load_flownet_weights,
)
from examples.vio_mha.models.networks import AttentionFusion, SoftFusion


def test_paper_parameter_counts_exact():
    paper = get_preset("paper")
    with torch.device("meta"):
        assert count_parameters(FlowNetEncoder(paper)) == 14_616_320
        assert count_parameters(IMUEncoder(paper)) == 8_400
        assert paper.visual_features == 30_720 and paper.inertial_features == 300
        totals = {k: count_parameters(build_model(k, paper)) for k in ("deepvo", "vinet", "soft", "mha")}
        assert totals == {"deepvo": 149_518_326, "vinet": 294_828_726, "soft": 58_969_014, "mha": 60_019_638}
        assert count_parameters(SoftFusion(512)) == 262_656
        assert count_parameters(AttentionFusion(512, 8)) == 1_313_280
        assert build_model("mha", paper).fusion_parameters() == 1_313_280


def test_params_cli_prints_table():
    out = subprocess.run([sys.executable, "-m", "examples.vio_mha", "params", "--preset", "paper"],
                         capture_output=True, text=True, check=True).stdout
    for figure in ("149,518,326", "294,828,726", "58,969,014", "60,019,638", "262,656", "1,313,280"):
        assert figure in out


@pytest.mark.parametrize("kind", ["deepvo", "vinet", "soft", "mha"])
def test_tiny_shapes_and_vision_only_deepvo(kind):
    torch.manual_seed(0)
    m = build_model(kind, TINY).eval()
    images = torch.randn(2, 4, 3, *TINY.image_size)
    imu = torch.randn(2, 3, 10, 6)
    out = m(images, imu)
    assert out.shape == (2, 3, 6)
    changed = m(images, imu + 1.0)
    if kind == "deepvo":
        torch.testing.assert_close(out, changed)  # sees no IMU
    else:
        assert not torch.allclose(out, changed)


def test_causal_mask_hides_the_future():
    torch.manual_seed(0)
    fusion = AttentionFusion(16, 4, causal=True).eval()
    x = torch.randn(1, 5, 16)
    y = x.clone()
    y[:, 3:] += 1.0
    torch.testing.assert_close(fusion(x)[:, :3], fusion(y)[:, :3])
    # the control: the same module without the mask (same weights) lets the future reach the past
    open_fusion = AttentionFusion(16, 4, causal=False).eval()
    open_fusion.load_state_dict(fusion.state_dict())
    assert not torch.allclose(open_fusion(x)[:, :3], open_fusion(y)[:, :3])


def test_bad_shapes_are_named():
    m = build_model("mha", TINY)
    with pytest.raises(ValueError, match="imu must be"):
        m(torch.randn(1, 3, 3, *TINY.image_size), torch.randn(1, 3, 10, 6))


def test_flownet_checkpoint_loading(tmp_path):
    torch.manual_seed(0)
    source = FlowNetEncoder(TINY)
    state = {f"module.{k}": v for k, v in source.state_dict().items()}
    state["deconv5.0.weight"] = torch.randn(3, 3)       # decoder keys are ignored
    state["predict_flow6.weight"] = torch.randn(2, 64, 3, 3)
    torch.save({"arch": "flownets_bn", "state_dict": state, "div_flow": 20}, tmp_path / "flownets_bn.pth.tar")
    target = FlowNetEncoder(TINY)
    loaded = load_flownet_weights(target, tmp_path / "flownets_bn.pth.tar")
    assert "conv1.0.weight" in loaded and "conv6.1.running_var" in loaded
    for k, v in source.state_dict().items():
        torch.testing.assert_close(target.state_dict()[k], v)
    wrong = {"state_dict": {"conv1.0.weight": torch.randn(64, 6, 7, 7)}}
    torch.save(wrong, tmp_path / "paper.pth")
    with pytest.raises(ValueError, match="conv1.0.weight has shape"):
        load_flownet_weights(FlowNetEncoder(TINY), tmp_path / "paper.pth")
