"""``afford kitti-heading``: a run's heading angle against a KITTI drive's yaw (afford.evaluate.kitti)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("kitti-heading")
    def kitti_heading(
        run: Path = typer.Argument(..., help="Training run folder (must predict heading_angle)."),
        drive: Path = typer.Argument(..., help="KITTI raw drive folder, e.g. 2011_09_26/2011_09_26_drive_0001_sync."),
        out: Path = typer.Option(..., "--out", help="Folder for frames.csv, study.json, study.md, heading.png."),
        camera: str = typer.Option("image_02", "--camera", help="KITTI camera folder (image_02: left colour)."),
        which: str = typer.Option("best", "--which", help="Checkpoint: best or last."),
        hfov_deg: float = typer.Option(100.0, "--hfov-deg", help="Horizontal field of view of the reprojected views."),
        view_size_px: int = typer.Option(227, "--view-size", help="Side of the reprojected square views (px)."),
        min_turn_deg: float = typer.Option(5.0, "--min-turn-deg", help="Score tracking only when the car turns at least this much."),
    ) -> None:
        """Does the predicted heading angle turn as the car turns? Compare it, frame by frame, with OXTS yaw and yaw rate."""
        from rich.console import Console

        from afford._io import check_out_dir
        from afford.evaluate.kitti import (
            KittiHeadingConfig,
            kitti_heading_study,
            read_kitti_drive,
            write_study,
        )
        from afford.train import check_run_dir, load_run

        config = KittiHeadingConfig(camera=camera, view_size_px=view_size_px, hfov_deg=hfov_deg,
                                    min_turn_deg=min_turn_deg, which=which)
        check_out_dir(out)
        check_run_dir(run)
        kitti = read_kitti_drive(drive, camera=camera)  # bad drive input fails before the model loads
        frames, summary = kitti_heading_study(load_run(run, which=which), kitti, config=config)
        write_study(frames, summary, out)
        console = Console(stderr=True)
        console.print(f"{summary['n_frames']} frames, {summary['duration_s']:.2f} s; car turns "
                      f"{summary['car_turn_deg']:.2f} deg (gyro agrees to {summary['gyro_vs_yaw_max_diff_deg']:.3f}); "
                      f"predicted change spreads {summary['pred_spread_deg']:.2f} deg, mean |heading angle| "
                      f"{summary['pred_mean_abs_deg']:.2f} deg")
        tr = summary["tracking"]
        if tr is None:
            console.print(f"tracking not scored: {summary['tracking_note']}")
        else:
            r = "undefined (constant prediction)" if tr["pearson_r"] is None else f"{tr['pearson_r']:.3f}"
            console.print(f"tracking: r {r}, slope {tr['slope']:.3f}, RMSE {tr['rmse_deg']:.2f} deg, "
                          f"rate RMSE {tr['rate_rmse_deg_s']:.2f} deg/s")
        console.print(f"wrote {out / 'study.md'}")
