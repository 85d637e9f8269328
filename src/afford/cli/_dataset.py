"""``afford build-dataset``, ``afford split`` and ``afford show``: labelled views on disk."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add the dataset commands to ``app``."""

    @app.command("build-dataset")
    def build_dataset_cmd(
        source: str = typer.Option(..., "--source", help="Panorama folder (GSV XML, sidecar, XMP), local:DIR, or synth:MAP[?n=..]."),
        osm: Path = typer.Option(..., "--osm", help="Map to label against (.osm, .osm.pbf, Overpass .json...)."),
        out: Path = typer.Option(..., "--out", help="Dataset folder (created; an unfinished build here is resumed)."),
        views_per_pano: int = typer.Option(6, "--views-per-pano", help="Views per panorama from the default yaw sampler."),
        yaw_offsets: str | None = typer.Option(None, "--yaw-offsets", help="Fixed yaw offsets from the car heading, e.g. 0,-30,30,180 (overrides the sampler)."),
        seed: int = typer.Option(0, "--seed", help="Seed of the yaw sampler."),
        size: int = typer.Option(227, "--size", help="View width and height in pixels."),
        fov: float = typer.Option(100.0, "--fov", help="Horizontal field of view, degrees."),
        quality: int = typer.Option(95, "--jpeg-quality", help="JPEG quality of the views."),
        bbox: str | None = typer.Option(None, "--bbox", help="S,W,N,E degrees: read only the map's roads that reach into this box (a city out of a country extract; W > E crosses the antimeridian). A local folder or synth: source whose panoramas the map's one frame cannot hold (the map spans more than ~500 km east-west) gets the box around them by itself."),
    ) -> None:
        """Crop every panorama to perspective views, label them from OSM, and write DIR/images + DIR/views.parquet."""
        import time

        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        from afford._errors import InputError
        from afford._io import sha256_file
        from afford.cli._summary import print_label_summary
        from afford.dataset.builder import BuildConfig, build_dataset, open_source
        from afford.geo import LocalFrame, bbox_around, parse_bbox
        from afford.imagery.crop import CropConfig
        from afford.label import summarize
        from afford.label.labeller import MAX_SCALE_ERROR
        from afford.label.regions import TILE_MARGIN_M, RegionalNetworks
        from afford.osm import RoadConfig, RoadNetwork, read_osm

        offsets = None
        if yaw_offsets:
            try:
                offsets = tuple(float(v) for v in yaw_offsets.split(","))
            except ValueError:
                raise InputError(f"--yaw-offsets {yaw_offsets!r} must be numbers separated by commas") from None
        config = BuildConfig(views_per_pano=views_per_pano, yaw_offsets_deg=offsets, seed=seed, jpeg_quality=quality,
                             crop=CropConfig(size_px=(size, size), fov_deg=fov))
        console = Console(stderr=True)
        t0 = time.perf_counter()
        panoramas = open_source(source)
        read_box = None if bbox is None else parse_bbox(bbox)
        positions = getattr(panoramas, "positions", None)  # a local folder and the renderer know them before any image
        lat, lon = positions() if callable(positions) and len(panoramas) else (None, None)
        road = RoadConfig()
        # panoramas spread wider than any frame holds (a continent): one network per 1-degree cell
        regional = lat is not None and LocalFrame.around(lat, lon).worst_scale_error(lat, lon)[1] > MAX_SCALE_ERROR
        boxed = None if read_box is None else [round(v, 7) for v in read_box]
        auto = f"auto: the roads within {TILE_MARGIN_M:,.0f} m of the panoramas"  # recorded so: resumes as they grow
        if regional and read_box is None:
            read_box, boxed = bbox_around(lat, lon, TILE_MARGIN_M), auto
        with console.status(f"reading {osm}"):
            data = read_osm(osm, highways=road.drivable_highways, buildings=False, bbox=read_box)
        if regional:
            console.print(f"{osm}: no one frame holds these panoramas; one network per 1-degree cell, of the "
                          "roads " + ("in --bbox" if bbox is not None else f"within {TILE_MARGIN_M:,.0f} m of them"),
                          soft_wrap=True)
            network = RegionalNetworks(data, road)
        else:
            # with a box, the frame is centred on the panoramas where they are known: one long road reaching
            # into the box would otherwise move it hundreds of km away
            frame = LocalFrame.around(lat, lon) if read_box is not None and lat is not None else None
            network = RoadNetwork.from_osm(data, road, frame=frame)
            if read_box is None and lat is not None and network.frame.worst_scale_error(lat, lon)[1] > MAX_SCALE_ERROR:
                # a city's panoramas in a country's map: the roads around them, in a frame centred on them
                read_box, boxed = bbox_around(lat, lon, TILE_MARGIN_M), auto
                console.print(f"{osm}: one frame cannot hold this map where the panoramas are; using only its "
                              f"roads within {TILE_MARGIN_M:,.0f} m of them", soft_wrap=True)
                network = RoadNetwork.from_osm(data.roads_within(read_box), road, frame=LocalFrame.around(lat, lon))
        # the map's content, not only its path: a map fetched again between a kill and the resume would
        # give the chunks already built one map's labels and the rest another's
        provenance = {"source": source, "osm": str(osm), "osm_sha256": sha256_file(osm)}
        if boxed is not None:  # the box picks the network (and its frame): a resume with another is refused
            provenance["bbox"] = boxed
        if regional:
            provenance["networks"] = "one per 1-degree cell"
        if hasattr(panoramas, "describe"):  # the renderer: its config and map (not run-dependent scene timings)
            provenance["renderer"] = {k: v for k, v in panoramas.describe().items() if k != "scene"}
        with Progress(TextColumn("[bold]building"), BarColumn(), MofNCompleteColumn(), TextColumn("panoramas"),
                      TimeElapsedColumn(), console=console) as bar:
            task = bar.add_task("build", total=len(panoramas) if hasattr(panoramas, "__len__") else None)
            result = build_dataset(panoramas, network, out, config, provenance=provenance,
                                   progress=lambda done, total: bar.update(task, completed=done, total=total))
        import pandas as pd

        views = pd.read_parquet(out / "views.parquet")
        what = "already complete" if result.already_complete else f"built in {time.perf_counter() - t0:.1f} s"
        console.print(f"{out}: {result.views:,} views of {result.panoramas:,} panoramas, {what}"
                      + (f"; {len(result.skipped)} panoramas skipped (see skipped.csv)" if result.skipped else ""),
                      soft_wrap=True)
        if result.source_changed:
            console.print(f"[yellow]{result.source_changed}[/yellow]", soft_wrap=True)
        print_label_summary(summarize(views), title=f"{out}: labels")

    @app.command("split")
    def split_cmd(
        dataset: Path = typer.Argument(..., help="Dataset folder."),
        by: str = typer.Option("longitude", "--by", help="longitude | latitude | block | random (random leaks nearby views: named on purpose)."),
        test_fraction: float = typer.Option(0.2, "--test-fraction", help="Share of panoramas held out for test."),
        val_fraction: float = typer.Option(0.1, "--val-fraction", help="Share of panoramas for validation."),
        buffer_m: float = typer.Option(30.0, "--buffer-m", help="Panoramas closer than this never fall on two sides."),
        block_m: float = typer.Option(250.0, "--block-m", help="Block size for --by block."),
        reverse: bool = typer.Option(False, "--reverse", help="Take the test area from the west (south) end."),
        seed: int = typer.Option(0, "--seed", help="Seed for --by block and random."),
        like: Path | None = typer.Option(None, "--like", help="Take each panorama's side from the nearest panorama of this "
                                         "split dataset (e.g. renders of a real dataset's map); --by and the fractions are then unused."),
        folds: int = typer.Option(0, "--folds", help="Geographic K-fold cross-validation: cut the panoramas into K parts "
                                  "by --by (strips, blocks); --fold is the test side, --test-fraction unused."),
        fold: int = typer.Option(0, "--fold", help="Which of the --folds parts is the test side (0 .. K-1)."),
        into: Path | None = typer.Option(None, "--into", help="Leave DATASET as it is and write the split into this light "
                                         "copy (own views.parquet, images linked): one folder per fold."),
    ) -> None:
        """Assign train/val/test geographically (whole panoramas, with a buffer between sides)."""
        from rich.console import Console
        from rich.table import Table

        from afford._errors import InputError
        from afford.dataset.split import SIDES, SplitConfig, split_dataset, split_dataset_like

        where = f" into {into}" if into is not None else ""
        if like is not None:
            if folds:
                raise InputError("--folds and --like exclude each other: --like copies another split as it is")
            counts = split_dataset_like(dataset, like, buffer_m=buffer_m, into=into)
            title = f"{dataset}: split like {like}, buffer {buffer_m:g} m{where}"
        else:
            counts = split_dataset(dataset, SplitConfig(by=by, test_fraction=test_fraction, val_fraction=val_fraction,
                                                        buffer_m=buffer_m, block_m=block_m, reverse=reverse, seed=seed,
                                                        folds=folds, fold=fold), into=into)
            title = (f"{dataset}: split by {by}" + (f", fold {fold} of {folds}" if folds else "")
                     + f", buffer {buffer_m:g} m{where}")
        table = Table(title=title)
        table.add_column("side")
        table.add_column("panoramas", justify="right")
        table.add_column("views", justify="right")
        for side in SIDES:
            if side in counts["panoramas"]:
                table.add_row(side, f"{counts['panoramas'][side]:,}", f"{counts['views'].get(side, 0):,}")
        console = Console()
        console.print(table)
        shared = {pair: c for pair, c in counts["shared_ways"].items() if c["ways"]}
        if shared:  # a split by position cannot avoid them: a long street crosses the boundary
            console.print("OSM ways on two sides: " + ", ".join(
                f"{pair} {c['ways']} (holding {c['views']:,} {pair.split('/')[1]} views)" for pair, c in shared.items()),
                soft_wrap=True)

    @app.command("show")
    def show_cmd(
        dataset: Path = typer.Argument(..., help="Dataset folder."),
        out: Path | None = typer.Option(None, "--out", help="PNG to write (default DIR/contact_sheet.png)."),
        n: int = typer.Option(48, "--n", help="Number of random views."),
        columns: int = typer.Option(8, "--columns", help="Views per row."),
        split: str | None = typer.Option(None, "--split", help="Only views of this split."),
        seed: int = typer.Option(0, "--seed", help="Which random views."),
    ) -> None:
        """Write a contact sheet: a grid of views with their labels written on them, to check labels by eye."""
        from afford.dataset.show import write_contact_sheet

        path, rows = write_contact_sheet(dataset, out or Path(dataset) / "contact_sheet.png", n=n, columns=columns,
                                         split=split, seed=seed)
        print(f"wrote {path} ({len(rows)} views)")
