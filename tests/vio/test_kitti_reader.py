"""The reader on a tiny KITTI tree built here: raw OXTS at 100 Hz with jitter and a gap, synced and extract
drives whose image rows are offset as in KITTI's sequence 04, the .mat form, windows, and a clear error for
every malformed input."""

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.io import savemat

from examples.vio_mha.data.kitti import KITTI_DRIVES, load_sequence, synchronise_imu
from examples.vio_mha.data.windows import contiguous_windows, random_windows, sequence_tensors
from examples.vio_mha.geometry import integrate
from examples.vio_mha.kitti_metrics import write_poses

FRAMES = 6
# camera times with jitter, as KITTI's: the cross-check of frame differences can see a shifted row
FRAME_T = np.arange(FRAMES) * 0.1 + np.array([0, 0.004, -0.003, 0.0035, -0.004, 0.003])


def oxts_value(t):
    """A linear-in-time IMU signal: interpolation reproduces it exactly."""
    return np.stack([1 + t, 2 - t, 9.81 + 0 * t, 0.1 * t, -0.2 * t, 0.3 + 0 * t], -1)


def stamp(base, seconds):
    return str(base + np.timedelta64(int(round(seconds * 1e9)), "ns")).replace("T", " ")


def build_tree(root, name="07", gap=False, extract_offset=3, sync_shift=0):
    """``extract_offset``: extra image rows at the start of the extract drive (never to be read);
    ``sync_shift``: extra rows at the start of the synced drive (a misaligned tree)."""
    seq = root / "sequences" / name
    (seq / "image_2").mkdir(parents=True)
    for i in range(FRAMES):
        Image.fromarray(np.full((8, 12, 3), i * 10, np.uint8)).save(seq / "image_2" / f"{i:06d}.png")
    np.savetxt(seq / "times.txt", FRAME_T, fmt="%.9f")
    rel = torch.zeros(FRAMES - 1, 6, dtype=torch.float64)
    rel[:, 2] = 1.0
    rel[:, 4] = 0.01
    write_poses(root / "poses" / f"{name}.txt", integrate(rel).numpy())
    date, drive, first, _ = KITTI_DRIVES[name]
    d = root / "raw" / date / f"{date}_drive_{drive}_extract"
    (d / "oxts" / "data").mkdir(parents=True)
    (d / "image_02").mkdir(parents=True)
    base = np.datetime64("2011-09-30T12:00:00", "ns")
    # OXTS starts 0.037 s before the first image, at 100 Hz with ±2 ms jitter
    rng = np.random.default_rng(0)
    t = -0.037 + np.arange(0, 60) * 0.01 + rng.uniform(-0.002, 0.002, 60)
    if gap:
        t = np.concatenate([t[:16], t[20:]])  # 50 ms without samples inside frame interval 1
    values = oxts_value(t)
    (d / "oxts" / "timestamps.txt").write_text("\n".join(stamp(base, s) for s in t) + "\n")
    for i, v in enumerate(values):
        fields = np.zeros(30)
        fields[11:14], fields[17:20] = v[:3], v[3:]
        (d / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(map(str, fields)) + "\n")
    synced = np.concatenate([0.1 * (np.arange(first + sync_shift) - first - sync_shift), FRAME_T])
    extract = np.concatenate([-0.1 * first - 0.1 * np.arange(extract_offset, 0, -1), synced])
    (d / "image_02" / "timestamps.txt").write_text("\n".join(stamp(base, x) for x in extract) + "\n")
    sync = root / "raw" / date / f"{date}_drive_{drive}_sync" / "image_02"
    sync.mkdir(parents=True)
    (sync / "timestamps.txt").write_text("\n".join(stamp(base, x) for x in synced) + "\n")
    return d


def expected_imu():
    q = np.concatenate([(FRAME_T[:-1, None] + np.diff(FRAME_T)[:, None] * np.arange(10) / 10).ravel(), FRAME_T[-1:]])
    return oxts_value(q)


def test_oxts_synchronised_to_ten_samples_per_interval(tmp_path):
    build_tree(tmp_path)  # the extract drive's image rows start 3 frames early: read, they would shift the IMU
    seq = load_sequence(tmp_path, "07")
    assert seq.imu.shape == ((FRAMES - 1) * 10 + 1, 6)
    np.testing.assert_allclose(seq.imu, expected_imu(), atol=1e-9)
    assert not seq.imu_gaps.any()


def test_missing_synced_timestamps_are_refused(tmp_path):
    build_tree(tmp_path)
    date, drive, _, _ = KITTI_DRIVES["07"]
    (tmp_path / "raw" / date / f"{date}_drive_{drive}_sync" / "image_02" / "timestamps.txt").unlink()
    with pytest.raises(ValueError, match=r"_sync/image_02/timestamps.txt: missing.*synced raw drive"):
        load_sequence(tmp_path, "07")


def test_synced_rows_offset_from_times_txt_are_refused_naming_the_offset(tmp_path):
    build_tree(tmp_path, sync_shift=2)
    with pytest.raises(ValueError, match=r"rows 0–5 disagree with .*times.txt by up to .* ms.*offset of \+2 frames"):
        load_sequence(tmp_path, "07")


def test_non_increasing_oxts_samples_are_dropped_and_counted(tmp_path):
    d = build_tree(tmp_path)
    lines = (d / "oxts/timestamps.txt").read_text().split("\n")[:-1]
    lines[10] = lines[9]  # a repeated time: that sample is dropped, the rest are used
    (d / "oxts/timestamps.txt").write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match="dropped 1 OXTS samples"):
        seq = load_sequence(tmp_path, "07")
    np.testing.assert_allclose(seq.imu, expected_imu(), atol=1e-9)  # linear signal: interpolation unchanged


def test_gap_is_flagged(tmp_path):
    build_tree(tmp_path, gap=True)
    seq = load_sequence(tmp_path, "07")
    assert seq.imu_gaps.tolist() == [False, True, False, False, False]


def test_mat_form_and_tensors(tmp_path):
    build_tree(tmp_path)
    (tmp_path / "imus").mkdir()
    savemat(tmp_path / "imus" / "07.mat", {"imu_data_interp": expected_imu()})
    seq = load_sequence(tmp_path, "07", imu="mat")
    np.testing.assert_allclose(seq.imu, expected_imu())
    st = sequence_tensors(seq, (8, 12))
    assert st.images.shape == (FRAMES, 3, 8, 12) and st.imu.shape == (FRAMES - 1, 10, 6)
    # interval k holds rows 10k … 10k+9, accelerometer in g, gyroscope in rad per 0.1 s
    np.testing.assert_allclose(st.imu[2, :, 3].numpy(), 10 * expected_imu()[20:30, 3], rtol=1e-6)
    np.testing.assert_allclose(st.imu[0, 0, 2].item(), 1.0, rtol=1e-6)
    (images, imu), y = st.window(1, 3)
    assert images.shape == (4, 3, 8, 12) and imu.shape == (3, 10, 6) and y.shape == (3, 6)
    torch.testing.assert_close(images[0], st.images[1].float() / 255 - 0.5)
    torch.testing.assert_close(y[:, 2], torch.ones(3))
    torch.testing.assert_close(y[:, 4], torch.full((3,), 0.01))


def test_windows_cover_every_step_once():
    w = contiguous_windows(23, 5)
    covered = [s + i for s, n in w for i in range(n)]
    assert covered == list(range(22))
    rng = np.random.default_rng(0)
    for s, n in random_windows(23, (3, 6), rng, count=200):
        assert 3 <= n <= 6 and s + n <= 22


def test_synchronise_linear_signal_directly():
    t = np.linspace(-0.1, 1.1, 200)
    out, gaps = synchronise_imu(t, oxts_value(t), np.array([0.0, 0.5, 1.0]), samples=10)
    q = np.concatenate([np.arange(10) * 0.05, 0.5 + np.arange(10) * 0.05, [1.0]])
    np.testing.assert_allclose(out, oxts_value(q), atol=1e-12)
    assert not gaps.any()


@pytest.mark.parametrize("corrupt, message", [
    (lambda r, d: (r / "sequences/07/image_2/000003.png").unlink(), "000003.png: missing image"),
    (lambda r, d: (r / "poses/07.txt").write_text("1 2 3\n"), "07.txt:1: .*12 numbers"),
    (lambda r, d: (r / "poses/07.txt").write_text((r / "poses/07.txt").read_text().split("\n", 1)[1]), "5 poses but 6"),
    (lambda r, d: (d / "oxts/data/0000000004.txt").write_text("1 2 3\n"), "0000000004.txt:1: .*30 fields, found 3"),
    (lambda r, d: (r / "sequences/07/times.txt").write_text("0\n0.1\n0.05\n0.3\n0.4\n0.5\n"),
     "times.txt:3: times must"),
    (lambda r, d: (d / "oxts/timestamps.txt").write_text("2011-09-30 12:00:00\nnot a time\n"), "timestamps.txt:2:"),
])
def test_malformed_inputs_name_file_and_line(tmp_path, corrupt, message):
    d = build_tree(tmp_path)
    corrupt(tmp_path, d)
    with pytest.raises(ValueError, match=message):
        load_sequence(tmp_path, "07")


def test_sequence_without_raw_drive():
    with pytest.raises(ValueError, match="03.*no public raw drive"):
        from examples.vio_mha.data.kitti import drive_dir
        drive_dir("/nowhere", "03")
