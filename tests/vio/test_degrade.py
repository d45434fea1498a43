"""Each degradation changes exactly what it claims."""

import pytest
import torch

from examples.vio_mha.data.degrade import (
    DEGRADATIONS,
    drop_images,
    drop_imu,
    get_degradation,
    imu_noise_bias,
    occlude,
    occlusion_size,
    salt_pepper_blur,
)
from examples.vio_mha.data.windows import ACCEL_SCALE, GYRO_SCALE


def batch(seed=0, b=3, t=6, h=64, w=192):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(b, t + 1, 3, h, w, generator=g) * 0.8 - 0.4,
            torch.randn(b, t, 10, 6, generator=g))


def gen(seed=1):
    return torch.Generator().manual_seed(seed)


def test_occlusion_patch_has_the_stated_size():
    images, _ = batch()
    assert occlusion_size((376, 1241)) == (200, 200)
    assert occlusion_size((184, 608)) == (98, 98)
    ph, pw = occlusion_size((64, 192))
    out = occlude(images, 1.0, gen())
    for i in range(images.shape[0]):
        for j in range(images.shape[1]):
            changed = (out[i, j] != images[i, j]).any(0)
            rows, cols = changed.any(1).nonzero(), changed.any(0).nonzero()
            assert rows.numel() == ph and cols.numel() == pw and changed.sum() == ph * pw
            assert (out[i, j][:, changed] == -0.5).all()


def test_missing_frames_are_all_zeros_and_others_untouched():
    images, _ = batch()
    out = drop_images(images, 0.4, gen())
    zero = (out == 0).flatten(2).all(2)
    same = (out == images).flatten(2).all(2)
    assert zero.any() and (zero | same).all() and (zero != same).all()


def test_salt_pepper_blur_touches_only_hit_frames():
    images, _ = batch()
    out = salt_pepper_blur(images, 0.5, gen(), amount=0.1, sigma=1.0)
    changed = (out != images).flatten(2).any(2)
    assert changed.any() and not changed.all()
    hit = out[changed]
    extreme = ((hit == 0.5) | (hit == -0.5)).all(1).float().mean()  # all channels saturated together
    assert 0.08 < extreme < 0.12


def test_imu_noise_on_accelerometer_and_bias_on_gyroscope():
    _, imu = batch()
    out = imu_noise_bias(imu, 1.0, gen(), accel_noise=0.5, gyro_bias=0.02)
    diff = out - imu
    assert diff[..., :3].std() == pytest.approx(0.5 * ACCEL_SCALE, rel=0.05)
    torch.testing.assert_close(diff[..., 3:].abs(), torch.full_like(diff[..., 3:], 0.02 * GYRO_SCALE))
    # one bias per window: the same across time and samples
    torch.testing.assert_close(diff[..., 3:], diff[:, :1, :1, 3:].expand_as(diff[..., 3:]))


def test_missing_imu_samples_are_zero():
    _, imu = batch()
    out = drop_imu(imu, 1.0, gen(), fraction=0.5)
    zero = (out == 0).all(-1)
    assert 0.4 < zero.float().mean() < 0.6
    assert ((out == imu).all(-1) | zero).all()


def test_presets_touch_only_their_sensor():
    images, imu = batch()
    i2, u2 = DEGRADATIONS["nominal"](images, imu, gen())
    assert torch.equal(i2, images) and torch.equal(u2, imu)
    i2, u2 = DEGRADATIONS["vision"](images, imu, gen())
    assert not torch.equal(i2, images) and torch.equal(u2, imu)
    i2, u2 = DEGRADATIONS["inertial"](images, imu, gen())
    assert torch.equal(i2, images) and not torch.equal(u2, imu)
    a = DEGRADATIONS["all"](images, imu, gen(7))
    b = DEGRADATIONS["all"](images, imu, gen(7))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])  # seeded
    with pytest.raises(ValueError, match="unknown degradation"):
        get_degradation("fog")
