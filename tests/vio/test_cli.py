"""The command line's answers to bad input: one ``error:`` line on stderr and exit status 2, no traceback."""

from examples.vio_mha.__main__ import main


def test_a_missing_data_root_is_an_error_line(tmp_path, capsys):
    status = main(["uncertainty", "--data-root", str(tmp_path / "nowhere"), "--checkpoint", str(tmp_path / "x.pt"),
                   "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("error: ") and "sequences" in err and "not found" in err and "Traceback" not in err


def test_kitti_eval_of_files_of_different_lengths(tmp_path, capsys):
    pose = "1 0 0 0 0 1 0 0 0 0 1 0\n"
    (tmp_path / "gt.txt").write_text(pose)
    (tmp_path / "est.txt").write_text(pose * 2)
    status = main(["kitti-eval", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt")])
    assert status == 2
    assert "has 1 poses" in capsys.readouterr().err


def test_a_missing_pose_file_is_an_error_line(tmp_path, capsys):
    status = main(["kitti-eval", "--gt", str(tmp_path / "none.txt"), "--est", str(tmp_path / "none.txt")])
    err = capsys.readouterr().err
    assert status == 2 and err.startswith("error: ") and "none.txt" in err
