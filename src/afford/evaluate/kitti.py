"""Heading angle against a KITTI drive's yaw: does the predicted heading angle turn as the car turns?

A car that turns by ``d`` degrees on a straight road changes its heading angle to the road by the same
``d`` (our heading angle is the camera's true-north bearing minus the road's). KITTI's OXTS unit gives
the car's true-north heading (``yaw``: radians from east, counter-clockwise) and its yaw rate (``wz``,
rad/s about the vehicle's up axis) at 10 Hz, so a trained run's heading-angle predictions on the
drive's camera frames can be compared, frame by frame, with the car's own bearing change and with the
integrated yaw rate. There is no road map in KITTI raw: the comparison assumes the road keeps its
direction over the frames compared (the study says so), and the predicted heading angle's size is
read against 0 (a car that follows its lane heads along the road), an assumption, not a label.

KITTI's rectified colour camera (``image_02``) sees about 81 x 29 degrees; our views are pinholes of
100 degrees horizontal field of view with square pixels (227 x 227). Each frame is reprojected into that
view geometry through the rectified intrinsics (``P_rect_02``, scaled to the frames' actual size), so a
ray keeps its angle; the part of the view the camera did not see is black and its share is reported
(``coverage``). No library reads KITTI raw's text files into this shape (``pykitti`` needs the full
drive folder layout and images named ``data/``), so :func:`read_kitti_drive` parses them directly.

Entry point: :func:`kitti_heading_study`; CLI ``afford kitti-heading RUN DRIVE --out DIR``.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from afford._errors import DataNotFoundError, InputError
from afford._io import (
    atomic_open,
    atomic_path,
    check_out_dir,
    remove_stale_temps,
    write_json_atomic,
)

OXTS_COLUMNS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az", "af", "al",
    "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy", "navstat", "numsats",
    "posmode", "velmode", "orimode",
)
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_STAMP = re.compile(r"\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}(\.\d{1,9})?$")

__all__ = ["KittiDrive", "KittiHeadingConfig", "kitti_heading_study", "kitti_to_view", "read_kitti_drive", "write_study"]


@dataclass(frozen=True)
class KittiHeadingConfig:
    """Settings of :func:`kitti_heading_study`.

    Attributes
    ----------
    camera
        KITTI camera folder (``image_02`` is the left colour camera; ``image_03`` the right one).
    view_size_px, hfov_deg
        The view geometry frames are reprojected into: the dataset's (227 px, 100 deg by default).
    min_turn_deg
        Tracking (correlation, slope, RMSE) is only scored when the car's bearing spans at least this
        many degrees over the frames; below it a model's frame-to-frame noise decides the numbers.
    which
        Checkpoint of the run: ``best`` or ``last``.
    """

    camera: str = "image_02"
    view_size_px: int = 227
    hfov_deg: float = 100.0
    min_turn_deg: float = 5.0
    which: str = "best"

    def __post_init__(self) -> None:
        if self.view_size_px < 8:
            raise InputError(f"view_size_px must be >= 8, got {self.view_size_px}")
        if not 10.0 <= self.hfov_deg <= 170.0:
            raise InputError(f"hfov_deg must be in [10, 170], got {self.hfov_deg}")
        if not self.min_turn_deg >= 0.0:
            raise InputError(f"min_turn_deg must be >= 0, got {self.min_turn_deg}")


@dataclass
class KittiDrive:
    """One KITTI raw drive: OXTS records, one camera's frames and its rectified intrinsics.

    Attributes
    ----------
    path
        The drive folder (``<date>/<date>_drive_XXXX_sync``).
    oxts
        ``(N, 30)`` OXTS values in KITTI's order (:data:`OXTS_COLUMNS`).
    oxts_time_s
        ``(N,)`` seconds since the drive's first OXTS record.
    frame_index, frame_time_s, image_paths
        Each camera frame: its index in the drive (from the file name), time on the same clock, file.
    intrinsics
        ``3 x 3`` pinhole matrix of the rectified camera, scaled to the frames' pixel size.
    image_size
        ``(width, height)`` of the frames in pixels.
    """

    path: Path
    oxts: np.ndarray
    oxts_time_s: np.ndarray
    frame_index: np.ndarray
    frame_time_s: np.ndarray
    image_paths: list[Path]
    intrinsics: np.ndarray
    image_size: tuple[int, int]

    def oxts_at(self, column: str, time_s: np.ndarray) -> np.ndarray:
        """An OXTS column linearly interpolated to ``time_s`` (``yaw`` is unwrapped first)."""
        values = self.oxts[:, OXTS_COLUMNS.index(column)]
        if column == "yaw":
            values = np.unwrap(values)
        return np.interp(time_s, self.oxts_time_s, values)

    def bearing_change_deg(self, time_s: np.ndarray) -> np.ndarray:
        """The car's true-north bearing at ``time_s`` minus its bearing at ``time_s[0]`` (clockwise positive), from ``yaw``."""
        bearing = -np.degrees(self.oxts_at("yaw", time_s))  # bearing = 90 deg - yaw: only changes matter
        return bearing - bearing[0]

    def integrated_yaw_rate_change_deg(self, time_s: np.ndarray) -> np.ndarray:
        """The same bearing change from the gyro alone: minus the time integral of ``wz`` (trapezoids on the OXTS clock)."""
        wz = self.oxts[:, OXTS_COLUMNS.index("wz")]
        t = self.oxts_time_s
        cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (wz[1:] + wz[:-1]) * np.diff(t))])
        turned = -np.degrees(np.interp(time_s, t, cumulative))
        return turned - turned[0]


def _read_timestamps(path: Path) -> np.ndarray:
    """KITTI ``timestamps.txt`` (``YYYY-MM-DD hh:mm:ss.fffffffff`` per line) -> datetime64[ns]."""
    if not path.is_file():
        raise DataNotFoundError("timestamps.txt not found (KITTI raw layout expected)", path=path)
    out = []
    for i, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            if not _STAMP.match(line.strip()):
                raise ValueError
            out.append(np.datetime64(line.strip().replace(" ", "T"), "ns"))
        except ValueError:
            raise InputError(f"not a KITTI timestamp: {line.strip()[:40]!r}", path=path, line=i) from None
    if not out:
        raise InputError("no timestamps", path=path)
    return np.array(out, dtype="datetime64[ns]")


def _read_oxts(folder: Path) -> np.ndarray:
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataNotFoundError("no OXTS records (oxts/data/*.txt)", path=folder)
    rows = []
    for f in files:
        parts = f.read_text(encoding="utf-8", errors="replace").split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise InputError("OXTS record has a non-numeric value", path=f, line=1) from None
        if len(values) != len(OXTS_COLUMNS):
            raise InputError(f"OXTS record has {len(values)} values, expected {len(OXTS_COLUMNS)}", path=f, line=1)
        bad = [name for name, v in zip(OXTS_COLUMNS, values, strict=True) if not np.isfinite(v)]
        if bad:  # a NaN yaw would turn into "the car turns by nan deg" and a study.json that is not JSON
            raise InputError(f"OXTS record has a non-finite {', '.join(bad[:3])}", path=f, line=1)
        rows.append(values)
    return np.array(rows, dtype=np.float64)


def _read_intrinsics(calib: Path, camera: str) -> tuple[np.ndarray, tuple[float, float]]:
    """``P_rect_XX`` (3 x 4) and ``S_rect_XX`` (width, height) of the camera from ``calib_cam_to_cam.txt``."""
    cam = camera.rsplit("_", 1)[-1]
    found: dict[str, list[float]] = {}
    for i, line in enumerate(calib.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        key, _, rest = line.partition(":")
        if key in (f"P_rect_{cam}", f"S_rect_{cam}"):
            try:
                found[key] = [float(v) for v in rest.split()]
            except ValueError:
                raise InputError(f"{key} is not numeric", path=calib, line=i) from None
    p, s = found.get(f"P_rect_{cam}"), found.get(f"S_rect_{cam}")
    if p is None or len(p) != 12 or s is None or len(s) != 2:
        raise InputError(f"no P_rect_{cam} (12 values) and S_rect_{cam} (2 values) for camera {camera}", path=calib)
    return np.array(p).reshape(3, 4), (s[0], s[1])


def _image_folder(camera_dir: Path) -> Path:
    """``image_XX/data`` as KITTI ships it, else the one sub-folder of ``image_XX`` that holds images."""
    if (camera_dir / "data").is_dir():
        return camera_dir / "data"
    candidates = [d for d in sorted(camera_dir.iterdir()) if d.is_dir()
                  and any(p.suffix.lower() in _IMAGE_SUFFIXES for p in d.iterdir())] if camera_dir.is_dir() else []
    if len(candidates) != 1:
        what = "no image folder" if not candidates else f"{len(candidates)} image folders ({', '.join(d.name for d in candidates)})"
        raise DataNotFoundError(f"{what}: expected {camera_dir.name}/data/*.png", path=camera_dir)
    return candidates[0]


def read_kitti_drive(path: str | Path, *, camera: str = "image_02") -> KittiDrive:
    """Read a KITTI raw drive folder: OXTS, one camera's frames and timestamps, its rectified intrinsics.

    ``path`` is the drive folder (``2011_09_26/2011_09_26_drive_0001_sync``); ``calib_cam_to_cam.txt``
    is looked for in it and in its parent (KITTI keeps it in the date folder). The intrinsics are scaled
    from ``S_rect`` to the frames' actual size, so downscaled frames work.

    Raises
    ------
    DataNotFoundError
        A missing folder or file (named).
    InputError
        A malformed record (file and line named), or frames whose index has no timestamp.
    """
    import cv2

    root = Path(path)
    if not root.is_dir():
        raise DataNotFoundError("no such KITTI drive folder", path=root)
    calib = next((c for c in (root / "calib_cam_to_cam.txt", root.parent / "calib_cam_to_cam.txt") if c.is_file()), None)
    if calib is None:
        raise DataNotFoundError("calib_cam_to_cam.txt not found here or in the parent folder", path=root)
    oxts = _read_oxts(root / "oxts" / "data")
    oxts_stamps = _read_timestamps(root / "oxts" / "timestamps.txt")
    if len(oxts_stamps) != len(oxts):
        raise InputError(f"{len(oxts_stamps)} timestamps for {len(oxts)} OXTS records", path=root / "oxts" / "timestamps.txt")
    cam_dir = root / camera
    frame_stamps = _read_timestamps(cam_dir / "timestamps.txt")
    folder = _image_folder(cam_dir)
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
    try:
        index = np.array([int(p.stem) for p in images], dtype=np.int64)
    except ValueError:
        raise InputError("frame names must be their index in the drive (0000000000.png ...)", path=folder) from None
    if len(index) and index.max() >= len(frame_stamps):
        raise InputError(f"frame {index.max()} has no timestamp ({len(frame_stamps)} lines)", path=cam_dir / "timestamps.txt")
    t0 = oxts_stamps[0]
    seconds = lambda stamps: (stamps - t0).astype("timedelta64[ns]").astype(np.float64) / 1e9  # noqa: E731
    oxts_time, frame_time = seconds(oxts_stamps), seconds(frame_stamps[index])
    outside = (frame_time < oxts_time[0] - 0.1) | (frame_time > oxts_time[-1] + 0.1)
    if outside.any():
        raise InputError(f"frame {index[outside][0]} lies outside the OXTS records' time span", path=cam_dir / "timestamps.txt")
    p_rect, (w_rect, h_rect) = _read_intrinsics(calib, camera)
    first = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED) if images else None
    if images and first is None:
        raise InputError("cannot decode image", path=images[0])
    height, width = first.shape[:2] if first is not None else (int(h_rect), int(w_rect))
    sx, sy = width / w_rect, height / h_rect
    # Pixel centres sit at integer coordinates (OpenCV's and KITTI's convention): scale about the image corner.
    k = np.array([[p_rect[0, 0] * sx, 0.0, (p_rect[0, 2] + 0.5) * sx - 0.5],
                  [0.0, p_rect[1, 1] * sy, (p_rect[1, 2] + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
    return KittiDrive(root, oxts, oxts_time, index, frame_time, images, k,
                      (int(width), int(height)))


def kitti_to_view(image_hwc: np.ndarray, intrinsics: np.ndarray, *, size_px: int = 227,
                  hfov_deg: float = 100.0) -> tuple[np.ndarray, float]:
    """Reproject a rectified pinhole frame into a square pinhole view of ``hfov_deg`` (optical axes aligned).

    Each view pixel's ray is projected into the frame through ``intrinsics`` and sampled bilinearly
    (OpenCV ``remap``); rays the frame did not see are black. Returns the ``(size_px, size_px, 3)`` view
    and ``coverage``, the share of view pixels the frame saw.
    """
    import cv2

    f_view = 0.5 * size_px / math.tan(math.radians(hfov_deg) / 2.0)
    grid = (np.arange(size_px, dtype=np.float64) + 0.5 - 0.5 * size_px) / f_view  # tan of each pixel's angle
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    map_x = np.broadcast_to((fx * grid + cx)[None, :], (size_px, size_px)).astype(np.float32)
    map_y = np.broadcast_to((fy * grid + cy)[:, None], (size_px, size_px)).astype(np.float32)
    h, w = image_hwc.shape[:2]
    seen = (map_x >= -0.5) & (map_x <= w - 0.5) & (map_y >= -0.5) & (map_y <= h - 0.5)
    view = cv2.remap(image_hwc, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    view[~seen] = 0
    return view, float(seen.mean())


def _tracking(pred_change: np.ndarray, car_change: np.ndarray) -> dict[str, float | None]:
    # A constant prediction has no correlation, a car that does not turn neither, nor a slope:
    # None, not NaN, in JSON (``--min-turn-deg 0`` lets a straight drive be scored)
    car_flat, pred_flat = np.ptp(car_change) == 0.0, np.ptp(pred_change) == 0.0
    return {
        "pearson_r": None if car_flat or pred_flat else float(np.corrcoef(car_change, pred_change)[0, 1]),
        "slope": None if car_flat else float(np.polyfit(car_change, pred_change, 1)[0]),
        "rmse_deg": float(np.sqrt(np.mean((pred_change - car_change) ** 2))),
    }


_CHUNK_FRAMES = 64  # frames decoded and predicted at once (memory stays flat on a long drive)


def kitti_heading_study(run: Any, drive: KittiDrive, *, config: KittiHeadingConfig | None = None) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Predict the heading angle on every frame of ``drive`` and compare its changes with the car's.

    Parameters
    ----------
    run
        A loaded run (:func:`afford.train.load_run`) that predicts ``heading_angle``.
    drive
        From :func:`read_kitti_drive`.

    Returns
    -------
    frames
        One row per frame: ``frame``, ``time_s``, ``speed_m_s``, ``yaw_rate_deg_s`` (clockwise positive),
        ``car_bearing_change_deg`` (OXTS yaw), ``gyro_bearing_change_deg`` (integrated ``wz``),
        ``pred_heading_angle_deg``, ``pred_change_deg`` (against the first frame, on the circle),
        ``pred_rate_deg_s`` (its finite difference), ``coverage``.
    summary
        ``n_frames``, ``duration_s``, ``car_turn_deg`` (range of the car's bearing change),
        ``pred_spread_deg``, ``pred_mean_abs_deg`` (against 0: a car following its lane),
        ``gyro_vs_yaw_max_diff_deg`` (the OXTS unit's own consistency), ``tracking`` (``pearson_r``, None for a
        constant prediction, ``slope``, ``rmse_deg`` of predicted against car bearing change, and ``rate_rmse_deg_s``) or
        ``None`` with ``tracking_note`` when the car turns less than ``min_turn_deg``.
    """
    from afford.geo import wrap_deg

    config = config or KittiHeadingConfig()
    if "heading_angle" not in tuple(run.tasks):
        raise InputError(f"the run predicts {', '.join(run.tasks)}, not heading_angle", path=getattr(run, "path", None))
    if len(drive.image_paths) < 2:
        raise InputError(f"{len(drive.image_paths)} frame(s): the study compares changes between frames, it needs >= 2",
                         path=drive.path)
    import cv2
    from rich.progress import Progress

    coverage: list[float] = []
    preds: list[np.ndarray] = []
    paths = list(drive.image_paths)
    with Progress(transient=True) as bar:  # a raw drive has up to ~5,000 frames: decode and predict a chunk at a time
        job = bar.add_task(f"predicting {len(paths)} frames", total=len(paths))
        for start in range(0, len(paths), _CHUNK_FRAMES):
            views = []
            for p in paths[start : start + _CHUNK_FRAMES]:
                bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise InputError("cannot decode image", path=p)
                view, cov = kitti_to_view(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), drive.intrinsics,
                                          size_px=config.view_size_px, hfov_deg=config.hfov_deg)
                views.append(view.transpose(2, 0, 1))
                coverage.append(cov)
            preds.append(np.asarray(run.predict(np.stack(views))["heading_angle"], dtype=np.float64))
            bar.advance(job, len(views))
    pred = np.concatenate(preds)
    t = drive.frame_time_s
    pred_change = wrap_deg(pred - pred[0], decimals=None)
    car_change = drive.bearing_change_deg(t)
    frames = pd.DataFrame({
        "frame": drive.frame_index,
        "time_s": np.round(t, 6),
        "speed_m_s": drive.oxts_at("vf", t),
        "yaw_rate_deg_s": -np.degrees(drive.oxts_at("wz", t)),
        "car_bearing_change_deg": car_change,
        "gyro_bearing_change_deg": drive.integrated_yaw_rate_change_deg(t),
        "pred_heading_angle_deg": pred,
        "pred_change_deg": pred_change,
        "pred_rate_deg_s": np.gradient(pred_change, t) if len(t) > 1 else np.zeros_like(t),
        "coverage": coverage,
    })
    turn = float(np.ptp(car_change))
    summary: dict[str, Any] = {
        "drive": str(drive.path),
        "camera": config.camera,
        "n_frames": len(frames),
        "duration_s": float(t[-1] - t[0]),
        "mean_speed_m_s": float(frames["speed_m_s"].mean()),
        "coverage": float(np.mean(coverage)),
        "car_turn_deg": turn,
        "gyro_vs_yaw_max_diff_deg": float(np.max(np.abs(frames["gyro_bearing_change_deg"] - car_change))),
        "pred_spread_deg": float(np.ptp(pred_change)),
        "pred_mean_abs_deg": float(np.mean(np.abs(pred))),
        "tracking": None,
        "tracking_note": "",
        "config": asdict(config),
        "assumptions": "the road keeps its direction over the frames (KITTI raw has no map); a car following "
                       "its lane has heading angle ~0 (pred_mean_abs_deg reads the predictions against 0)",
    }
    if turn >= config.min_turn_deg and len(frames) >= 3:
        summary["tracking"] = _tracking(pred_change, car_change) | {
            "rate_rmse_deg_s": float(np.sqrt(np.mean((frames["pred_rate_deg_s"] - frames["yaw_rate_deg_s"]) ** 2))),
        }
    elif len(frames) < 3:
        summary["tracking_note"] = (
            f"only {len(frames)} frame(s) ({summary['duration_s']:.2f} s, the car turning {turn:.2f} deg): tracking "
            "needs at least 3; run the study on more frames")
    else:
        summary["tracking_note"] = (
            f"the car turns by {turn:.2f} deg over these {len(frames)} frames ({summary['duration_s']:.2f} s), below "
            f"min_turn_deg {config.min_turn_deg:g}: too little to test whether the prediction turns with the car "
            f"(its own spread is {summary['pred_spread_deg']:.2f} deg); run the study on a longer drive or more frames")
    return frames, summary


def write_study(frames: pd.DataFrame, summary: dict[str, Any], out: str | Path) -> Path:
    """Write ``frames.csv``, ``study.json``, ``study.md`` and ``heading.png`` to ``out`` (each atomically)."""
    out = check_out_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out, ("frames.csv", "study.json", "study.md", "heading.png"))  # of writes a kill cut short
    with atomic_open(out / "frames.csv") as f:
        frames.to_csv(f, index=False, float_format="%.4f")
    write_json_atomic(out / "study.json", summary)
    _figure(frames, out / "heading.png")
    tr = summary["tracking"]
    lines = [
        "# Heading angle against the car's yaw (KITTI)", "",
        f"Drive `{summary['drive']}`, camera {summary['camera']}: {summary['n_frames']} frames over "
        f"{summary['duration_s']:.2f} s at {summary['mean_speed_m_s']:.1f} m/s; each frame reprojected into the "
        f"{summary['config']['hfov_deg']:g} deg, {summary['config']['view_size_px']} px view geometry "
        f"(the camera fills {100 * summary['coverage']:.0f} % of it, the rest is black).", "",
        "| quantity | value |", "|---|---|",
        f"| car's bearing change over the frames (OXTS yaw) | {summary['car_turn_deg']:.2f} deg |",
        f"| integrated yaw rate vs OXTS yaw, max difference | {summary['gyro_vs_yaw_max_diff_deg']:.3f} deg |",
        f"| predicted heading angle, spread of its change | {summary['pred_spread_deg']:.2f} deg |",
        f"| predicted heading angle, mean absolute (vs 0) | {summary['pred_mean_abs_deg']:.2f} deg |",
    ]
    if tr is not None:
        fmt = lambda v: "undefined" if v is None else f"{v:.3f}"  # noqa: E731
        lines += [f"| tracking: Pearson r (predicted vs car change) | {fmt(tr['pearson_r'])} |",
                  f"| tracking: slope (1 = turns with the car) | {fmt(tr['slope'])} |",
                  f"| tracking: RMSE of the change | {tr['rmse_deg']:.2f} deg |",
                  f"| rate: RMSE predicted vs yaw rate | {tr['rate_rmse_deg_s']:.2f} deg/s |"]
    lines += ["", f"Assumptions: {summary['assumptions']}.", ""]
    if summary["tracking_note"]:
        lines += [f"Not scored: {summary['tracking_note']}.", ""]
    lines += ["![heading](heading.png)", "", "Per frame: `frames.csv`; everything: `study.json`.", ""]
    with atomic_open(out / "study.md") as f:
        f.write("\n".join(lines))
    return out


def _figure(frames: pd.DataFrame, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    t = frames["time_s"] - frames["time_s"].iloc[0]
    ax.plot(t, frames["car_bearing_change_deg"], "-", color="#333333", label="car bearing change (OXTS yaw)")
    ax.plot(t, frames["gyro_bearing_change_deg"], "--", color="#9e9e9e", label="integrated yaw rate")
    ax.plot(t, frames["pred_change_deg"], "o-", color="#1f77b4", label="predicted heading angle change")
    ax.set_xlabel("time since first frame (s)")
    ax.set_ylabel("change since first frame (deg, clockwise +)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=150)

