"""``afford osm``: fetch maps from Overpass and inspect road networks."""

from __future__ import annotations

from pathlib import Path

import typer

osm_app = typer.Typer(help="Fetch OpenStreetMap data and inspect road networks.", no_args_is_help=True)


@osm_app.command("fetch")
def fetch(
    bbox: str = typer.Option(..., "--bbox", help="S,W,N,E in degrees (W > E: a box across the antimeridian, asked as its two halves)."),
    out: Path = typer.Option(..., "--out", help="Output .json or .json.gz (Overpass JSON)."),
    url: str | None = typer.Option(None, "--url", help="Overpass interpreter URL (default: $AFFORD_OVERPASS_URL or overpass-api.de)."),
    cache_dir: Path | None = typer.Option(None, "--cache-dir", help="Cache folder (default: $AFFORD_CACHE_DIR/overpass or ~/.cache/afford/overpass)."),
    timeout_s: float = typer.Option(600.0, "--timeout", help="Limit on one request attempt, seconds: the server's query time and the download together."),
    retries: int = typer.Option(4, "--retries", help="Further attempts after a transient failure."),
) -> None:
    """Download every highway and building way in a bounding box from the Overpass API (cached on disk)."""
    import dataclasses

    from rich.console import Console

    from afford._http import _redact
    from afford.geo import parse_bbox
    from afford.osm import OverpassConfig, fetch_overpass

    box = parse_bbox(bbox)
    cfg = OverpassConfig()
    cfg = dataclasses.replace(cfg, url=url or cfg.url, http=dataclasses.replace(cfg.http, timeout_s=timeout_s, retries=retries))
    console = Console(stderr=True)
    with console.status(f"asking {_redact(cfg.url)} for {box}"):
        path = fetch_overpass(box, out, config=cfg, cache_dir=cache_dir)
    console.print(f"wrote {path} ({path.stat().st_size:,} bytes)")


@osm_app.command("info")
def info(osm: Path = typer.Argument(..., help="Map file (.osm, .osm.pbf, Overpass .json...).")) -> None:
    """Print a map's drivable network: ways, edges, junctions, dead ends, kilometres of road."""
    from rich.console import Console
    from rich.table import Table

    from afford.label.labeller import MAX_SCALE_ERROR
    from afford.osm import RoadNetwork

    net = RoadNetwork.from_file(osm, buildings=False)
    Console().print(f"[bold]{osm}[/bold]", soft_wrap=True)
    table = Table()
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for key, value in net.summary().items():
        table.add_row(key, f"{value:,.1f}" if isinstance(value, float) else f"{value:,}")
    # how far one frame holds this map: its scale error grows away from the central meridian (docs/scale.md)
    lat, lon = net.frame.to_latlon(net.node_xy[:, 0], net.node_xy[:, 1])
    _, stretch = net.frame.worst_scale_error(lat, lon, net.node_xy[:, 0])
    table.add_row("frame centre (lat, lon)", f"{net.frame.lat0_deg:.4f}, {net.frame.lon0_deg:.4f}")
    table.add_row("distance stretch at the widest node, %", f"{100 * stretch:.4f}")
    Console().print(table)
    if stretch > MAX_SCALE_ERROR:
        Console().print(f"[yellow]one frame stretches this map's distances by up to {100 * stretch:.2f} %: label_views "
                        f"refuses views beyond {100 * MAX_SCALE_ERROR:g} %; afford label reads the roads around its "
                        "views, build-dataset takes --bbox (docs/scale.md)[/yellow]")


def register(app: typer.Typer) -> None:
    """Add the ``osm`` group to ``app``."""
    app.add_typer(osm_app, name="osm")
