"""``afford fetch gsv`` and ``afford fetch mapillary``: resumable downloads of street-level imagery."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:  # heavy imports stay inside the commands so `afford --help` is fast
    from afford.imagery.crawl import CrawlReport

fetch_app = typer.Typer(
    help="Download street-level imagery into a folder (resumable: rerun the same command after an interruption).",
    no_args_is_help=True,
)


def _latlon(text: str) -> tuple[float, float]:
    from afford._errors import InputError

    parts = text.split(",")
    try:
        lat, lon = (float(p) for p in parts)
    except ValueError:
        raise InputError(f"--near {text!r} is not LAT,LON in degrees") from None
    # here, not in the crawl: a crawl folder records its --near before seeding, and would then refuse
    # the corrected command as "a different crawl"
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):  # NaN fails too
        raise InputError(f"--near {text!r} is outside WGS84 degrees (lat in [-90, 90], lon in [-180, 180])")
    return lat, lon


def _base_url(text: str | None) -> str | None:
    """``--base-url`` checked: an ``http://`` or ``https://`` origin with a host."""
    from urllib.parse import urlsplit

    from afford._errors import InputError

    if text is None:
        return None
    problem = None
    try:
        parts = urlsplit(text)  # raises ValueError for a bad IPv6 literal ("http://[::1:8080")
        if parts.scheme not in ("http", "https") or not parts.hostname:
            problem = "is not an http:// or https:// URL with a host"
        else:
            parts.port  # noqa: B018 (raises ValueError for a port that is not a number in 0-65535)
            parts.hostname.encode("idna")  # an empty label ("a..b") or one over 63 characters fails
    except ValueError as exc:  # UnicodeError is a ValueError
        problem = f"has a bad host or port ({exc})"
    if problem:
        raise InputError(f"--base-url {text!r} {problem} (e.g. http://127.0.0.1:8080)")
    return text


def _http_config(rate: float, timeout: float, retries: int) -> Any:
    from afford._errors import InputError
    from afford._http import HttpConfig

    if rate < 0 or timeout <= 0 or retries < 0:
        raise InputError("--rate must be >= 0, --timeout > 0 and --retries >= 0")
    return HttpConfig(timeout_s=timeout, retries=retries, rate_per_s=rate)


def _run(source: Any, out: Path, *, seeds: Any, job: dict[str, Any], config: Any) -> CrawlReport:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from afford.imagery.crawl import CrawlProgress, crawl

    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("failed {task.fields[failed]}  queued {task.fields[pending]}"), TimeElapsedColumn(),
        transient=False,
    ) as bar:
        task = bar.add_task(f"{source.name} -> {out}", total=config.max_panos, failed=0, pending=0)

        def show(p: CrawlProgress) -> None:
            bar.update(task, completed=p.done, failed=p.failed, pending=p.pending)

        report = crawl(source, out, seeds=seeds, job=job, config=config, progress=show)
        bar.update(task, completed=report.done, failed=report.failed, pending=report.pending)
    return report


def _summary(report: CrawlReport) -> None:
    from rich.console import Console

    from afford.imagery.crawl import SIDECAR_FILE

    reasons = ", ".join(f"{k} {v}" for k, v in report.failed_by_reason.items()) or "none"
    Console().print(
        f"saved {report.done} ({report.downloaded} downloaded now, {report.verified_existing} found on disk), "
        f"failed {report.failed} ({reasons}), queued {report.pending}; stopped: {report.stopped}; "
        f"list: {report.out_dir / SIDECAR_FILE}"
    )
    if report.failed_by_reason.get("network"):
        Console().print(f"{report.failed_by_reason['network']} failed for network reasons: "
                        "rerun the same command to retry them")


@fetch_app.command("gsv")
def fetch_gsv(
    out: Path = typer.Option(..., "--out", help="Output folder: panos/<id>.jpg, panoramas.csv, crawl_state.sqlite."),
    seed: str = typer.Option(None, "--seed", help="Panorama id where the breadth-first crawl starts."),
    near: str = typer.Option(None, "--near", help="LAT,LON: start at the panorama nearest to this point."),
    max_panos: int = typer.Option(100, "--max", help="Stop after this many saved panoramas (earlier runs count)."),
    zoom: int = typer.Option(1, "--zoom", help="Tile level 0-5 (1: 832 or 1024 px wide, enough for 227 px crops)."),
    rate: float = typer.Option(5.0, "--rate", help="Most requests per second (metadata and tiles together; 0: no limit)."),
    radius: float = typer.Option(50.0, "--radius", help="Search radius of --near, metres."),
    timeout: float = typer.Option(30.0, "--timeout", help="Limit on one request attempt, seconds, from sending it to the last byte of the answer."),
    retries: int = typer.Option(4, "--retries", help="Retries of a request after a timeout, 429 or 5xx."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Retry panoramas that failed in earlier runs."),
    third_party: bool = typer.Option(False, "--include-third-party", help="Also accept user-contributed panoramas."),
    base_url: str = typer.Option(None, "--base-url", help="Send all requests to this origin (a mirror or a test server)."),
) -> None:
    """Crawl Street View breadth-first over panorama links from --seed or --near, as the paper does.

    Each panorama is saved at --zoom as DIR/panos/<id>.jpg and listed in DIR/panoramas.csv (pano_id, image, lat, lon, heading_deg, capture_date, links, source, and the rig's pitch_deg, roll_deg where Street View gives them; these do not level the crops yet: docs/gsv-tilt.md), which LocalFolderSource(DIR, format="sidecar") reads back. Black or partly black stitches are recorded as failed, never saved.

    Interrupted? Rerun the same command: nothing is lost or downloaded twice.
    """
    from afford._errors import InputError
    from afford.imagery.crawl import CrawlConfig, CrawlState
    from afford.imagery.streetview import StreetViewConfig, StreetViewSource

    if (seed is None) == (near is None):
        raise InputError("give exactly one of --seed PANO_ID and --near LAT,LON")
    latlon = None if near is None else _latlon(near)
    sv_config = StreetViewConfig(zoom=zoom, radius_m=radius, include_third_party=third_party)
    http = _http_config(rate, timeout, retries)
    with StreetViewSource(config=sv_config, http=http, base_url=_base_url(base_url)) as source:
        job = {"source": source.name, "seed": seed, "near": None if latlon is None else list(latlon), **source.identity()}
        if seed is not None:
            seeds: Any = [seed]
        else:
            def seeds(state: CrawlState) -> bool:
                if sum(state.counts().values()):
                    return False  # seeded in an earlier run
                found = source.seed_near(*latlon)
                with state.transaction():
                    return state.add([found], level=0) > 0

        config = CrawlConfig(max_panos=max_panos, retry_failed=retry_failed)
        _summary(_run(source, out, seeds=seeds, job=job, config=config))


@fetch_app.command("mapillary")
def fetch_mapillary(
    bbox: str = typer.Option(..., "--bbox", help="S,W,N,E in degrees, e.g. 37.79,-122.41,37.80,-122.40 (W > E crosses the antimeridian)."),
    out: Path = typer.Option(..., "--out", help="Output folder: panos/, perspective/, panoramas.csv, perspective.csv."),
    panos_only: bool = typer.Option(False, "--panos-only", help="Keep only 360 panoramas."),
    max_images: int = typer.Option(None, "--max", help="Stop after this many saved images (default: all in the box)."),
    token_file: Path = typer.Option(None, "--token-file", help="File holding the access token (else $MAPILLARY_TOKEN)."),
    rate: float = typer.Option(10.0, "--rate", help="Most requests per second (0: no limit)."),
    timeout: float = typer.Option(30.0, "--timeout", help="Limit on one request attempt, seconds, from sending it to the last byte of the answer."),
    retries: int = typer.Option(4, "--retries", help="Retries of a request after a timeout, 429 or 5xx."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Retry images that failed in earlier runs."),
    page_limit: int = typer.Option(2000, "--page-limit", help="Images per listing request (Mapillary allows 2000)."),
    base_url: str = typer.Option(None, "--base-url", help="Graph API origin (a mirror or a test server)."),
) -> None:
    """Download the Mapillary images in a bounding box (Graph API v4), with their 2048 px thumbnails.

    360 images go to DIR/panos/ and DIR/panoramas.csv (the sidecar format LocalFolderSource reads; heading = computed compass angle = centre column); perspective images, unless --panos-only, go to DIR/perspective/ and DIR/perspective.csv with the camera heading. Full listing pages are split into quarters so nothing is silently truncated. The token is never printed.

    Interrupted? Rerun the same command to resume.
    """
    from afford.imagery.crawl import CrawlConfig
    from afford.imagery.mapillary import (
        API_BASE,
        BBox,
        MapillaryConfig,
        MapillarySource,
        read_token,
    )

    box = BBox.parse(bbox)
    token = read_token(token_file)
    ml_config = MapillaryConfig(page_limit=page_limit, panos_only=panos_only)
    http = _http_config(rate, timeout, retries)
    with MapillarySource(box, token=token, config=ml_config, http=http, base_url=_base_url(base_url) or API_BASE) as source:
        job = {"source": source.name, **source.identity()}
        config = CrawlConfig(max_panos=max_images, follow_links=False, retry_failed=retry_failed)
        report = _run(source, out, seeds=source.seeder(), job=job, config=config)
        _summary(report)
        if source.truncated:
            typer.echo(f"warning: {len(source.truncated)} boxes returned a full page at the minimum size; "
                       "some images there may be missing", err=True)
            _record_truncated(out, [b.api_param() for b in source.truncated])


def _record_truncated(out: Path, boxes: list[str]) -> None:
    """Add the possibly truncated boxes to the crawl's ``crawl.json`` (``truncated_boxes``), so the summary
    of a crawl that a later run finished still says where images may be missing."""
    import json

    from afford._io import write_json_atomic
    from afford.imagery.crawl import SUMMARY_FILE

    summary = json.loads((out / SUMMARY_FILE).read_text(encoding="utf-8"))
    summary["truncated_boxes"] = sorted(boxes)
    write_json_atomic(out / SUMMARY_FILE, summary)


def register(app: typer.Typer) -> None:
    """Add this module's commands to ``app``."""
    app.add_typer(fetch_app, name="fetch")
