"""The street-view renderer on Helsinki: scene build, perspective views/s, panoramas/s.

Compares the direct perspective path (``SynthSource.render_views``, what the dataset builder
uses) with what a user would otherwise do: render the equirectangular panorama and crop the
views from it with :mod:`afford.imagery.crop`. Same poses, same machine, same run.
"""

from __future__ import annotations

import os
import time

from rich.table import Table

YAWS = (-60.0, -30.0, 0.0, 30.0, 60.0, 180.0, 90.0, -90.0)  # views per pose, relative to the car


def run(console, quick: bool) -> None:
    from afford.imagery.crop import CropConfig, Cropper
    from afford.osm import RoadNetwork
    from afford.synth import SynthSource, helsinki_pbf
    from afford.synth.render import RendererUnavailableError

    n_pose = 12 if quick else 60
    n_pano = 4 if quick else 20
    t0 = time.perf_counter()
    network = RoadNetwork.from_file(helsinki_pbf())
    t_map = time.perf_counter() - t0
    t0 = time.perf_counter()
    src = SynthSource(network, n_panos=max(n_pose, n_pano) + 2, seed=0)
    t_poses = time.perf_counter() - t0
    scene = src.scene
    try:
        t0 = time.perf_counter()
        _ = src.renderer  # creates the GL context
        t_ctx = time.perf_counter() - t0
    except RendererUnavailableError as exc:
        console.print(f"[yellow]skipped: {exc}[/yellow]")
        return
    renderer_name = src.renderer.ctx.info.get("GL_RENDERER", "?")
    yaws = lambda i: [src.poses.heading_deg[i] + y for y in YAWS]  # noqa: E731
    cropper = Cropper(CropConfig())
    src.render_views(0, [0.0])  # warm up shaders
    # and the crop path's 8 remap tables (the YAWS relative to the car, the same for every pose), which
    # the first timed panorama would otherwise build
    cropper.crop_many(src.render_panorama(0), yaws(0), heading_deg=src.poses.heading_deg[0])

    cpu: dict[str, float] = {}

    def timed(fn, n, key):
        """Wall seconds for n calls; CPU seconds of all threads (llvmpipe's included) go to cpu[key]."""
        t, c = time.perf_counter(), time.process_time()
        for i in range(1, n + 1):
            fn(i)
        cpu[key] = time.process_time() - c
        return time.perf_counter() - t

    t_batch = timed(lambda i: src.render_views(i, yaws(i)), n_pose, "batch")
    t_single = timed(lambda i: [src.render_views(i, [y]) for y in yaws(i)[:2]], n_pose, "single")
    t_pano = timed(lambda i: src.render_panorama(i), n_pano, "pano")
    t_pano_crop = timed(lambda i: cropper.crop_many(src.render_panorama(i), yaws(i), heading_deg=src.poses.heading_deg[i]), n_pano, "crop")
    n_views = {"batch": n_pose * len(YAWS), "single": n_pose * 2, "pano": n_pano, "crop": n_pano * len(YAWS)}
    cpu_ms = {k: f"{1000 * v / n_views[k]:.1f} ms" for k, v in cpu.items()}

    table = Table(title=f"synth renderer, Helsinki ({scene.counts['osm_buildings']} OSM + {scene.counts['generated_buildings']} generated "
                        f"buildings, {scene.counts['road_triangles'] + scene.counts['lit_triangles']:,} triangles) on {renderer_name}, "
                        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    table.add_column("step")
    table.add_column("rate", justify="right")
    table.add_column("wall time", justify="right")
    table.add_column("CPU time, all threads", justify="right")
    table.add_row("read map (pyosmium)", "", f"{t_map:.2f} s", "")
    table.add_row(f"layout + {len(src.poses)} poses", "", f"{t_poses:.2f} s", "")
    table.add_row("scene build (once per map)", "", f"{scene.build_s:.2f} s", "")
    table.add_row("GL context + upload", "", f"{t_ctx:.2f} s", "")
    table.add_row("perspective 227x227, 8 views per call", f"[bold]{n_views['batch'] / t_batch:.0f} views/s[/bold]",
                  f"{1000 * t_batch / n_views['batch']:.1f} ms/view", cpu_ms["batch"] + "/view")
    table.add_row("perspective 227x227, 1 view per call", f"{n_views['single'] / t_single:.0f} views/s",
                  f"{1000 * t_single / n_views['single']:.1f} ms/view", cpu_ms["single"] + "/view")
    table.add_row(f"panorama {src.config.pano_size[0]}x{src.config.pano_size[1]}", f"{n_pano / t_pano:.1f} panos/s",
                  f"{1000 * t_pano / n_pano:.0f} ms/pano", cpu_ms["pano"] + "/pano")
    table.add_row("alternative: panorama + crop 8 views (afford.imagery.crop)", f"{n_views['crop'] / t_pano_crop:.0f} views/s",
                  f"{1000 * t_pano_crop / n_views['crop']:.1f} ms/view", cpu_ms["crop"] + "/view")  # fmt: skip
    console.print(table)
    console.print("[dim]direct views render each crop's frustum only; the panorama path draws six cube faces and resamples.[/dim]")
    src.close()
