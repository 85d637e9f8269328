"""afford.evaluate.kitti: KITTI raw reading, reprojection into the view geometry, the heading-vs-yaw study."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from afford._errors import DataNotFoundError, InputError
from afford.cli import main
from afford.evaluate.kitti import (
    KittiHeadingConfig,
    kitti_heading_study,
    kitti_to_view,
    read_kitti_drive,
    write_study,
)
from afford.geo import wrap_deg

KITTI_DRIVE = ("kitti-raw-2011_09_26_drive_0001", "2011_09_26", "2011_09_26_drive_0001_sync")


def _stamp(seconds: float) -> str:
    whole = int(seconds)
    return f"2011-09-26 13:02:{25 + whole:02d}.{int(round((seconds - whole) * 1e9)):09d}"


def make_drive(root: Path, *, n: int = 20, bearing_rate_deg_s: float = 4.0, size=(320, 100)) -> Path:
    """A KITTI-layout drive: 10 Hz OXTS turning at a constant rate, ``n`` frames, a calib file."""
    drive = root / "2011_09_26" / "2011_09_26_drive_0099_sync"
    (drive / "oxts" / "data").mkdir(parents=True)
    (drive / "image_02" / "data").mkdir(parents=True)
    w, h = size
    (drive.parent / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\n"
        f"S_rect_02: {2 * w:e} {2 * h:e}\n"
        f"P_rect_02: {2 * 0.8 * w:e} 0 {w - 0.5:e} 44.8 0 {2 * 0.8 * w:e} {h - 0.5:e} 0.2 0 0 1 0.0027\n")
    stamps = []
    wz = -math.radians(bearing_rate_deg_s)  # counter-clockwise positive: a clockwise (right) turn is negative
    for i in range(n + 1):  # one OXTS record past the last frame, as the frames lag it by 3 ms
        t = 0.1 * i
        yaw = -2.6 + wz * t
        values = [49.0, 8.43, 116.0, 0.0, 0.0, yaw, 0, 0, 10.0, 0, 0, 0, 0, 9.8, 0, 0, 9.8, 0, 0, wz, 0, 0, wz,
                  0.1, 0.1, 4, 10, 5, 5, 6]
        (drive / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(f"{v:.10g}" for v in values) + "\n")
        stamps.append(_stamp(t))
        if i == n:
            break
        img = np.full((h, w, 3), 40 + 10 * (i % 10), np.uint8)
        cv2.line(img, (w // 2, h // 2), (i * 10 % w, h - 1), (255, 255, 255), 3)
        cv2.imwrite(str(drive / "image_02" / "data" / f"{i:010d}.png"), img)
    (drive / "oxts" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    (drive / "image_02" / "timestamps.txt").write_text("\n".join(_stamp(0.1 * i + 0.003) for i in range(n + 1)) + "\n")
    return drive


class FakeRun:
    """Duck-typed run: returns preset heading angles in frame order."""

    def __init__(self, values, tasks=("heading_angle",)):
        self.values = np.asarray(values, dtype=float)
        self.tasks = tasks
        self.path = Path("fake-run")

    def predict(self, images):
        """The next ``len(images)`` values: the study may predict the frames a chunk at a time, in order."""
        assert images.dtype == np.uint8 and images.shape[1] == 3
        self.seen = getattr(self, "seen", 0) + len(images)
        return {"heading_angle": self.values[self.seen - len(images) : self.seen]}


def test_real_kitti_drive_reads_and_its_gyro_agrees_with_its_yaw(shared_data):
    drive = read_kitti_drive(shared_data.joinpath(*KITTI_DRIVE))
    assert drive.oxts.shape == (108, 30)
    assert list(drive.frame_index) == [0, 1, 2, 3, 4, 5]
    assert drive.image_size == (497, 150)
    assert drive.intrinsics[0, 0] == pytest.approx(721.5377 * 497 / 1242, rel=1e-6)
    assert drive.intrinsics[1, 2] == pytest.approx((172.854 + 0.5) * 0.4 - 0.5, rel=1e-4)
    # PROVENANCE.md: yaw spans -2.6087 .. -2.7546 rad, a right-hand (clockwise: bearing grows) drift of about 8 deg.
    whole = drive.bearing_change_deg(drive.oxts_time_s)
    assert whole.max() == pytest.approx(math.degrees(2.7546 - 2.6087), abs=0.05) and whole.min() == 0.0
    assert abs(drive.integrated_yaw_rate_change_deg(drive.oxts_time_s)[-1] - whole[-1]) < 0.5
    six = drive.bearing_change_deg(drive.frame_time_s)
    assert 0.5 < six[-1] < 1.0  # the 6 frames span half a second: under one degree of turning
    view, coverage = kitti_to_view(cv2.imread(str(drive.image_paths[0])), drive.intrinsics)
    assert view.shape == (227, 227, 3)
    # 81 x 29 deg of a 100 x 100 deg pinhole: the tangent extents' product.
    assert coverage == pytest.approx((497 / 2 / drive.intrinsics[0, 0]) * (150 / 2 / drive.intrinsics[1, 1])
                                     / math.tan(math.radians(50)) ** 2, rel=0.03)


def test_reprojection_keeps_each_rays_angle():
    k = np.array([[200.0, 0, 199.5], [0, 180.0, 99.5], [0, 0, 1]])
    frame = np.zeros((200, 400, 3), np.uint8)
    az, el = math.radians(20.0), math.radians(-8.0)  # right of centre, above the horizon (image y grows down)
    u0, v0 = 199.5 + 200.0 * math.tan(az), 99.5 + 180.0 * math.tan(el)
    cv2.circle(frame, (round(u0), round(v0)), 2, (255, 255, 255), -1)
    size, hfov = 227, 100.0
    view, coverage = kitti_to_view(frame, k, size_px=size, hfov_deg=hfov)
    f = size / 2 / math.tan(math.radians(hfov / 2))
    ys, xs = np.nonzero(view[..., 0] > 64)
    weights = view[ys, xs, 0].astype(float)
    # Pixel u's centre looks along tan = (u + 0.5 - size/2) / f.
    assert np.average(xs, weights=weights) == pytest.approx(f * math.tan(az) + size / 2 - 0.5, abs=0.6)
    assert np.average(ys, weights=weights) == pytest.approx(f * math.tan(el) + size / 2 - 0.5, abs=0.6)
    expected = min(1.0, 200 / 200 / (size / 2 / f)) * min(1.0, 100 / 180 / (size / 2 / f))
    assert coverage == pytest.approx(expected, abs=0.02)


def test_study_scores_a_prediction_that_turns_with_the_car(tmp_path):
    drive = read_kitti_drive(make_drive(tmp_path, n=20, bearing_rate_deg_s=4.0))
    truth = drive.bearing_change_deg(drive.frame_time_s)
    assert truth[-1] == pytest.approx(4.0 * (drive.frame_time_s[-1] - drive.frame_time_s[0]), rel=1e-6)
    # Heading angles near the wrap: 178 + change crosses +180 and must still read as the same change.
    frames, summary = kitti_heading_study(FakeRun(wrap_deg(178.0 + truth, decimals=None)), drive)
    assert summary["car_turn_deg"] == pytest.approx(7.6, abs=0.01)
    assert summary["gyro_vs_yaw_max_diff_deg"] < 1e-6
    tr = summary["tracking"]
    assert tr["pearson_r"] == pytest.approx(1.0, abs=1e-9)
    assert tr["slope"] == pytest.approx(1.0, abs=1e-9)
    assert tr["rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    assert tr["rate_rmse_deg_s"] == pytest.approx(0.0, abs=1e-6)
    assert frames["yaw_rate_deg_s"].to_numpy() == pytest.approx(np.full(20, 4.0))
    # A prediction that does not move is slope 0, RMSE the turn's own spread.
    _, flat = kitti_heading_study(FakeRun(np.full(20, 3.0)), drive)
    assert flat["tracking"]["slope"] == pytest.approx(0.0, abs=1e-9) and flat["tracking"]["pearson_r"] is None
    assert flat["tracking"]["rmse_deg"] == pytest.approx(np.sqrt(np.mean(truth**2)), rel=1e-9)
    assert flat["pred_mean_abs_deg"] == pytest.approx(3.0)
    (tmp_path / "study").mkdir()
    (tmp_path / "study" / ".study.json.k1ll3d.tmp").write_bytes(b"partial")  # a killed earlier study's: removed
    out = write_study(frames, summary, tmp_path / "study")
    assert not list(out.glob(".*.tmp"))
    assert json.loads((out / "study.json").read_text())["tracking"]["slope"] == pytest.approx(1.0)
    assert (out / "heading.png").stat().st_size > 0 and "Pearson r" in (out / "study.md").read_text()
    assert len((out / "frames.csv").read_text().splitlines()) == 21



def test_study_says_why_it_does_not_score_a_drive_that_barely_turns(tmp_path):
    drive = read_kitti_drive(make_drive(tmp_path, n=6, bearing_rate_deg_s=1.0))
    _, summary = kitti_heading_study(FakeRun(np.arange(6.0)), drive, config=KittiHeadingConfig(min_turn_deg=5.0))
    assert summary["tracking"] is None
    assert "turns by 0.50 deg" in summary["tracking_note"] and "min_turn_deg 5" in summary["tracking_note"]


def test_undefined_tracking_numbers_are_null_and_the_study_is_still_written(tmp_path):
    # a constant prediction (no correlation) crashed study.md; a straight drive scored with
    # --min-turn-deg 0 (no slope) wrote NaN, which strict JSON readers refuse
    turning = read_kitti_drive(make_drive(tmp_path / "turn", n=20, bearing_rate_deg_s=4.0))
    frames, summary = kitti_heading_study(FakeRun(np.full(20, 3.0)), turning)
    assert "| undefined |" in (write_study(frames, summary, tmp_path / "flat") / "study.md").read_text()
    straight = read_kitti_drive(make_drive(tmp_path / "straight", n=20, bearing_rate_deg_s=0.0))
    frames, summary = kitti_heading_study(FakeRun(np.arange(20.0)), straight, config=KittiHeadingConfig(min_turn_deg=0.0))
    assert summary["tracking"]["slope"] is None and summary["tracking"]["pearson_r"] is None
    out = write_study(frames, summary, tmp_path / "straight-study")
    json.loads((out / "study.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in study.json"))


def test_bad_kitti_input_gives_one_clear_error(tmp_path):
    drive = make_drive(tmp_path)
    with pytest.raises(InputError, match="predicts num_lanes, not heading_angle"):
        kitti_heading_study(FakeRun(np.zeros(20), tasks=("num_lanes",)), read_kitti_drive(drive))
    stamps = drive / "image_02" / "timestamps.txt"
    stamps.write_text(stamps.read_text().replace("13:02:25.003", "13:02:24.003"))
    with pytest.raises(InputError, match="frame 0 lies outside the OXTS records' time span"):
        read_kitti_drive(drive)
    stamps.write_text(stamps.read_text().replace("13:02:24.003", "13:02:25.003 x"))
    with pytest.raises(InputError, match=r"timestamps.txt:1: not a KITTI timestamp"):
        read_kitti_drive(drive)
    stamps.write_text(stamps.read_text().replace(" x", ""))
    (drive / "oxts" / "data" / "0000000003.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match=r"0000000003.txt:1: OXTS record has 3 values, expected 30"):
        read_kitti_drive(drive)
    (drive.parent / "calib_cam_to_cam.txt").unlink()
    with pytest.raises(DataNotFoundError, match="calib_cam_to_cam.txt not found"):
        read_kitti_drive(drive)
    with pytest.raises(DataNotFoundError, match="no such KITTI drive folder"):
        read_kitti_drive(tmp_path / "nowhere")


def test_cli_kitti_heading_end_to_end_with_a_trained_run(tmp_path, capsys):
    from afford.dataset.synthetic import make_toy_dataset
    from afford.train import TrainConfig, train

    toy = make_toy_dataset(tmp_path / "toy", 96, seed=1, size=48)
    run = tmp_path / "run"
    train(toy, TrainConfig(model="afford-net", input_size=48, epochs=1, batch_size=32, augment="none", seed=0,
                           device="cpu", checkpoint_minutes=0), run, progress=False)
    drive = make_drive(tmp_path / "kitti", n=12, bearing_rate_deg_s=6.0)
    out = tmp_path / "study"
    assert main(["kitti-heading", str(run), str(drive), "--out", str(out)]) == 0
    summary = json.loads((out / "study.json").read_text())
    assert summary["n_frames"] == 12 and summary["tracking"] is not None
    assert summary["car_turn_deg"] == pytest.approx(6.6, abs=0.01)
    assert "tracking: r" in capsys.readouterr().err
    assert main(["kitti-heading", str(run), str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "no such KITTI drive folder" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert main(["kitti-heading", str(run), str(drive), "--out", str(tmp_path / "afile")]) == 2
    assert "--out names a file, not a folder" in capsys.readouterr().err


def test_an_out_below_a_file_is_refused_before_any_work(tmp_path):
    from afford._io import check_out_dir

    (tmp_path / "afile").write_text("x")
    for out in (tmp_path / "afile", tmp_path / "afile" / "study"):
        with pytest.raises(InputError, match="--out"):
            check_out_dir(out)
    assert check_out_dir(tmp_path / "new" / "study") == tmp_path / "new" / "study"


def test_a_long_drive_is_predicted_in_chunks_in_frame_order(tmp_path):
    """More frames than one chunk: every frame gets its own prediction, in order (memory stays flat)."""
    from afford.evaluate import kitti

    n = 2 * kitti._CHUNK_FRAMES + 5
    drive = read_kitti_drive(make_drive(tmp_path, n=n, size=(64, 24)))
    values = wrap_deg(np.arange(n) * 0.7, decimals=None)
    frames, summary = kitti_heading_study(FakeRun(values), drive, config=KittiHeadingConfig(view_size_px=32))
    assert summary["n_frames"] == n and len(frames) == n
    np.testing.assert_allclose(frames["pred_heading_angle_deg"], values)
    assert frames["coverage"].notna().all()
