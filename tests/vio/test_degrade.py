"""Each degradation does exactly what its docs say, at the tiny and the paper image sizes, and reports what
it hit; overlapping windows agree because a whole sequence is degraded once."""

import numpy as np
import pytest
import torch
from scipy import ndimage

from examples.vio_mha.data.degrade import (
    CORRUPTIONS,
    DEGRADATIONS,
    IMU_RATE,
    Hits,
    blur_sigma_px,
    bursts,
    degradation_seed,
    degrade_sequence,
    degrade_split,
    drop_imu,
    get_degradation,
    imu_noise,
    noise_blur,
    occlude,
    occlusion_size,
    repeat_missing,
)
from examples.vio_mha.data.windows import ACCEL_SCALE, GYRO_SCALE, SequenceTensors, WindowLoader

SIZES = [(64, 192), (184, 608)]


def images(f=8, size=(64, 192), seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(1, 255, (f, 3, *size), generator=g, dtype=torch.uint8)  # no pure black or white


def imu(t=40, seed=0):
    return torch.randn(t, 10, 6, generator=torch.Generator().manual_seed(seed))


def gen(seed=1):
    return torch.Generator().manual_seed(seed)


def hits(n, idx):
    m = torch.zeros(n, dtype=torch.bool)
    m[list(idx)] = True
    return m


@pytest.mark.parametrize("size", SIZES)
def test_occlusion_is_one_black_patch_of_the_scaled_size_in_hit_frames_only(size):
    assert occlusion_size((376, 1241)) == (200, 200)
    ph, pw = occlusion_size(size)
    assert (ph, pw) == (round(200 * size[0] / 376), round(200 * size[1] / 1241))
    x = images(size=size)
    hit = hits(len(x), [1, 4, 5])
    out = occlude(x, hit, gen())
    for i in range(len(x)):
        changed = (out[i] != x[i]).any(0)
        if not hit[i]:
            assert not changed.any()
            continue
        rows, cols = changed.any(1).nonzero().flatten(), changed.any(0).nonzero().flatten()
        assert len(rows) == ph and len(cols) == pw and changed.sum() == ph * pw
        assert rows[-1] - rows[0] == ph - 1 and cols[-1] - cols[0] == pw - 1  # one rectangle
        assert (out[i][:, changed] == 0).all()


@pytest.mark.parametrize("size", SIZES)
def test_noise_blur_is_the_scaled_gaussian_blur_plus_salt_and_pepper(size):
    sigma = blur_sigma_px(4.0, size)
    assert sigma == pytest.approx(4.0 * size[0] / 376) and blur_sigma_px(4.0, (376, 1241)) == 4.0
    x = images(size=size)
    hit = hits(len(x), [0, 3])
    out = noise_blur(x, hit, gen(), amount=0.1, sigma_kitti=4.0)
    assert torch.equal(out[~hit], x[~hit])
    for i in hit.nonzero().flatten().tolist():
        # the oracle: scipy's Gaussian filter with the same truncation (3σ) and replicated borders
        ref = ndimage.gaussian_filter(x[i].double().numpy(), sigma=(0, sigma, sigma), mode="nearest", truncate=3.0)
        ref = np.clip(np.round(ref), 0, 255)
        salt = (out[i] == 255).all(0) | (out[i] == 0).all(0)
        assert 0.08 < salt.float().mean() < 0.12
        np.testing.assert_allclose(out[i][:, ~salt].double().numpy(), ref[:, ~salt.numpy()], atol=1.0)


def runs(mask):
    """(start, length) of every run of True."""
    out, start = [], None
    for i, m in enumerate(mask.tolist() + [False]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i - start))
            start = None
    return out


@pytest.mark.parametrize("prob, length", [(0.3, 5), (0.1, 3), (0.3, 1)])
def test_bursts_cover_the_stated_fraction_in_runs_of_the_stated_length(prob, length):
    hit, index = bursts(200_000, prob, length, gen())
    assert hit.float().mean() == pytest.approx(prob, abs=0.005)
    lengths = [n for s, n in runs(hit) if s + n < len(hit)]
    assert min(lengths) >= length  # overlapping bursts merge into longer runs, never shorter ones
    assert np.mean([n == length for n in lengths]) > 0.5
    assert (index.diff() >= 0).all() and (index.diff() <= 1).all()


def test_occlusion_stays_in_place_within_a_burst():
    x = images(f=12)
    burst = torch.tensor([-1, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2])
    hit = burst >= 0
    out = occlude(x, hit, gen(), burst)
    corner = {i: tuple((out[i] != x[i]).any(0).nonzero()[0].tolist()) for i in range(1, 12)}
    for b in range(3):
        assert len({corner[i] for i in range(12) if burst[i] == b}) == 1  # one place per burst
    assert len({corner[1], corner[4], corner[8]}) == 3  # drawn anew per burst
    for seed in range(3):  # the presets use bursts: every run of occluded frames is at least 5 long
        _, _, h = get_degradation("occlusion").apply(images(f=60), imu(59), gen(seed))
        assert h.occlusion.any() and all(n >= 5 for s, n in runs(h.occlusion) if s + n < 60)


def test_missing_frames_repeat_the_last_frame_that_arrived():
    x = images(f=7)
    hit = hits(7, [2, 3, 5])
    out = repeat_missing(x, hit)
    for i, j in enumerate([0, 1, 1, 1, 4, 4, 6]):
        assert torch.equal(out[i], x[j])
    # the preset never drops frame 0
    for seed in range(5):
        _, _, h = get_degradation("nominal", missing_images=1.0).apply(x, imu(6), gen(seed))
        assert not h.missing_images[0] and h.missing_images[1:].all()


def test_imu_noise_is_accelerometer_noise_in_hit_intervals_and_a_persistent_gyro_bias():
    u = imu(t=400)
    hit = hits(400, range(0, 400, 2))
    out = imu_noise(u, hit, gen(), accel_noise=0.5, gyro_bias=0.02, gyro_walk=0.002)  # not the defaults
    d = out - u
    assert d[hit][..., :3].std() == pytest.approx(0.5 * ACCEL_SCALE, rel=0.05)
    assert torch.count_nonzero(d[~hit][..., :3]) == 0
    bias = d[..., 3:].reshape(-1, 3) / GYRO_SCALE  # rad/s, per sample, in every interval
    steps = bias.diff(dim=0)
    assert steps.std() == pytest.approx(0.002 / IMU_RATE ** 0.5, rel=0.05)  # a random walk of 0.002 rad/s/√s
    assert (bias[0].abs() - 0.02).abs().max() < 1e-3  # starting at ±0.02 rad/s per axis
    assert (bias[0].sign() == bias[:50].sign()).all()  # persistent, not redrawn per interval


def test_missing_imu_samples_are_re_interpolated_from_the_samples_that_arrived():
    u = imu(t=30)
    hit = hits(30, [3, 4, 10, 29])
    out = drop_imu(u, hit, gen(), fraction=0.5)
    changed = (out != u).any(-1)
    assert changed.any() and not changed[~hit].any()
    stream, new = u.reshape(-1, 6), out.reshape(-1, 6)
    lost = changed.flatten()
    for k in lost.nonzero().flatten().tolist():  # linear between the nearest kept neighbours (or held at the end)
        lo = max((i for i in range(k) if not lost[i]), default=None)
        hi = min((i for i in range(k + 1, len(lost)) if not lost[i]), default=None)
        if hi is None:
            expected = stream[lo]
        else:
            w = (k - lo) / (hi - lo)
            expected = (1 - w) * stream[lo] + w * stream[hi]
        torch.testing.assert_close(new[k], expected, atol=1e-5, rtol=0)
    # a signal linear in time is unchanged: interpolation, not zeros
    line = torch.linspace(0, 1, 300).view(30, 10, 1).expand(30, 10, 6).contiguous()
    torch.testing.assert_close(drop_imu(line, torch.ones(30, dtype=torch.bool), gen(), 0.5)[:-1],
                               line[:-1], atol=1e-6, rtol=0)


def test_hit_masks_per_interval():
    f = 6
    h = Hits(hits(f, [2]), hits(f, []), hits(f, [5]), hits(f - 1, [0]), hits(f - 1, []))
    assert h.interval("occlusion").tolist() == [False, True, True, False, False]
    assert h.interval("missing_images").tolist() == [False, False, False, False, True]
    assert h.interval("vision").tolist() == [False, True, True, False, True]
    assert h.interval("inertial").tolist() == [True, False, False, False, False]
    assert h.interval("any").tolist() == [True, True, True, False, True]


def sequence(f=40, size=(64, 192), seed=0):
    return SequenceTensors("07", images(f, size, seed), imu(f - 1, seed), torch.randn(f - 1, 6), np.zeros((f, 4, 4)),
                           np.zeros(f - 1, dtype=bool))


@pytest.mark.parametrize("size", SIZES)
def test_presets_touch_only_their_sensor_and_their_hits(size):
    seq = sequence(size=size)
    out, h = degrade_sequence(seq, DEGRADATIONS["nominal"], 0)
    assert torch.equal(out.images, seq.images) and torch.equal(out.imu, seq.imu) and not h.interval("any").any()
    out, h = degrade_sequence(seq, DEGRADATIONS["vision"], 0)
    assert not torch.equal(out.images, seq.images) and torch.equal(out.imu, seq.imu)
    frame_changed = (out.images != seq.images).flatten(1).any(1)
    touched = h.occlusion | h.noise_blur | h.missing_images
    assert torch.equal(frame_changed, touched) and not h.interval("inertial").any()
    out, h = degrade_sequence(seq, DEGRADATIONS["inertial"], 0)
    assert torch.equal(out.images, seq.images) and not torch.equal(out.imu, seq.imu)
    assert not h.interval("vision").any() and h.imu_noise.any() and h.missing_imu.any()
    for name, d in CORRUPTIONS.items():
        _, h = degrade_sequence(seq, d, 0)
        others = [n for n in ("occlusion", "noise_blur", "missing_images") if n != name]
        assert getattr(h, name).any() and not any(getattr(h, n).any() for n in others)
    with pytest.raises(ValueError, match="unknown degradation"):
        get_degradation("fog")


def test_a_sequence_is_degraded_once_so_overlapping_windows_agree():
    """A hit frame shared by two windows is corrupted in both, identically: the corruption belongs to the
    sequence, not to the window (degrading each window afresh would redraw the occlusion's place)."""
    seq = sequence()
    (a, ha), (b, hb) = degrade_split({"07": seq}, "all"), degrade_split({"07": seq}, "all")
    assert torch.equal(a["07"].images, b["07"].images) and torch.equal(a["07"].imu, b["07"].imu)
    assert torch.equal(ha["07"].interval(), hb["07"].interval())
    (images, _), _ = next(iter(WindowLoader(a, [("07", 5, 10), ("07", 10, 10)], batch_size=2)))
    i1, i2 = images
    clean = seq.images.float() / 255.0 - 0.5
    frames = torch.arange(10, 16)
    hit = ha["07"].occlusion[frames] | ha["07"].noise_blur[frames] | ha["07"].missing_images[frames]
    assert hit.any()
    assert torch.equal(i1[5:], i2[:6])  # the shared frames 10–15 agree
    changed = (i1[5:] != clean[frames]).flatten(1).any(1)
    assert torch.equal(changed, hit)  # and they are corrupted exactly where hit
    assert degradation_seed("vision", "07") != degradation_seed("vision", "07-val")
    assert degradation_seed("vision", "07") != degradation_seed("all", "07")
    assert degradation_seed("vision", "07", seed=1) != degradation_seed("vision", "07")
