"""``afford label``: the seven affordances for a table of views."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add ``label`` to ``app``."""

    @app.command()
    def label(
        osm: Path = typer.Option(..., "--osm", help="Map: .osm, .osm.bz2, .osm.gz, .osm.pbf or Overpass .json[.gz]."),
        views: Path = typer.Option(..., "--views", help="CSV/Parquet with view_id, lat, lon, heading_deg [, travel_heading_deg]."),
        out: Path = typer.Option(..., "--out", help="Labels file, .csv or .parquet (by extension)."),
        config: Path | None = typer.Option(None, "--config", help="JSON file overriding LabelConfig thresholds."),
        diagnostics: bool = typer.Option(False, "--diagnostics", help="Also write the quantities that explain each label."),
    ) -> None:
        """Label views from OSM: heading angle, drivable heading, intersection ahead and distance, lanes, wrong way, bike lane."""
        import json

        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        from afford._errors import InputError
        from afford.cli._summary import print_label_summary
        from afford.geo import bbox_around
        from afford.label import LabelConfig, label_views_in_map, summarize
        from afford.label.io import check_table_path, read_view_table, write_label_table
        from afford.label.regions import TILE_MARGIN_M
        from afford.osm import RoadConfig, read_osm

        check_table_path(out, inputs=(views, osm))  # before any work: a bad --out must not cost a whole labelling run
        console = Console(stderr=True)
        table = read_view_table(views)
        cfg = LabelConfig()
        if config is not None:
            try:
                values = json.loads(Path(config).read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:  # ValueError: not JSON, or not UTF-8 text
                raise InputError(f"cannot read label config ({exc})", path=config) from None
            if not isinstance(values, dict):
                raise InputError(f"label config must be a JSON object of thresholds, not {type(values).__name__}",
                                 path=config)
            try:
                cfg = LabelConfig.from_dict(values)
            except InputError as exc:  # unknown keys, bad values: name the file
                raise InputError(exc.reason, path=config) from None
        road = RoadConfig()
        with console.status(f"reading {osm}"):
            # the roads near the views only: a city's views against a country extract keep the city's
            # roads in memory, in a frame centred on them (label_views_in_map tiles views spread wider)
            box = bbox_around(table["lat"], table["lon"], TILE_MARGIN_M) if len(table) else None
            data = read_osm(osm, highways=road.drivable_highways, buildings=False, bbox=box)
        with Progress(TextColumn("[bold]labelling"), BarColumn(), MofNCompleteColumn(), TextColumn("views"),
                      TimeElapsedColumn(), console=console, transient=True) as bar:
            task = bar.add_task("label", total=len(table))
            labels = label_views_in_map(data, table, cfg, road_config=road, diagnostics=diagnostics,
                                        progress=lambda n: bar.advance(task, n))
        write_label_table(labels, out, config={"label": cfg.to_dict(), "road": road.to_dict(), "osm": str(osm)})
        print_label_summary(summarize(labels), title=f"{out}: {len(labels):,} views")
