"""Did the model see the places it is scored on? Geographic overlap of a run's training data with a split.

A geographic split keeps a dataset's own test area apart from its training area, but a run can
also learn a place through another dataset: pre-training (``afford train --init-from``) on renders
of the whole map, or a model scored on a dataset built from the same streets as the one it was
trained on. :func:`training_overlap` follows the run's training dataset and its ``init_from``
chain, and counts the evaluated panoramas that lie within ``radius_m`` of a panorama any of those
datasets trained on (``split == "train"``). ``afford evaluate`` records it in ``metrics.json``
(``training_overlap``) and warns in ``report.md`` and on the console when it is not zero.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from afford.dataset.reader import views_hash
from afford.geo import LocalFrame, pairs_within_m

OVERLAP_RADIUS_M = 30.0  # the split's default buffer: closer than this, two cameras see the same street
_MAX_CHAIN = 16  # init_from links followed at most (a loop of runs pointing at each other ends here)


def _resolve_init(init_from: str, run_dir: Path) -> Path | None:
    """The run folder (or checkpoint's folder) ``init_from`` names: as stored (absolute since runs record
    it so), else relative to the current folder, else a sibling of ``run_dir`` of that name."""
    if not init_from:
        return None
    p = Path(init_from)
    for cand in (p, run_dir.parent / p.name):
        if cand.is_file():  # a checkpoint file: its run folder holds config.json
            cand = cand.parent
        if (cand / "config.json").is_file():
            return cand
    return None


def training_sources(run_config: dict[str, Any], run_dir: str | Path) -> list[dict[str, Any]]:
    """Every (run, dataset) whose training split shaped this run's weights, the run itself first.

    Each entry: ``{"run": folder, "dataset": path or "", "found": whether its views.parquet is there,
    "changed_since_training": whether that views.parquet differs from the one the run recorded
    (``dataset_hash``: re-split or rebuilt since, so its train split may not be the one trained on)}``;
    an ``init_from`` that cannot be found ends the chain with ``{"run": init_from, "found": False}``.
    """
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    config, folder = dict(run_config), Path(run_dir)
    for _ in range(_MAX_CHAIN):
        dataset = str(config.get("dataset") or "")
        found = bool(dataset) and (Path(dataset) / "views.parquet").is_file()
        recorded = str(config.get("dataset_hash") or "")
        out.append({"run": str(folder), "dataset": dataset, "found": found,
                    "changed_since_training": bool(found and recorded and views_hash(dataset) != recorded)})
        seen.add(str(folder.resolve()))
        init = str(config.get("init_from") or "")
        if not init:
            break
        nxt = _resolve_init(init, folder)
        if nxt is None:
            out.append({"run": init, "dataset": "", "found": False})
            break
        if str(nxt.resolve()) in seen:
            break
        folder = nxt
        try:
            config = json.loads((nxt / "config.json").read_text())
        except (OSError, ValueError):
            out.append({"run": str(nxt), "dataset": "", "found": False})
            break
    return out


def _panoramas(views: pd.DataFrame) -> pd.DataFrame | None:
    """One position per panorama (per view where there is no ``pano_id``); ``None`` without ``lat``/``lon``."""
    if not {"lat", "lon"} <= set(views.columns):
        return None
    key = "pano_id" if "pano_id" in views.columns else "view_id"
    return views.dropna(subset=["lat", "lon"]).groupby(key, sort=False)[["lat", "lon"]].first()


def training_overlap(run_config: dict[str, Any], run_dir: str | Path, evaluated: pd.DataFrame,
                     *, radius_m: float = OVERLAP_RADIUS_M) -> list[dict[str, Any]]:  # fmt: skip
    """Per training source, how many evaluated panoramas lie within ``radius_m`` of one it trained on.

    Parameters
    ----------
    run_config, run_dir
        The run's ``config.json`` content and folder (:func:`training_sources`).
    evaluated
        The evaluated views (``pano_id``, ``lat``, ``lon``).
    radius_m
        Camera-to-camera distance, metres.

    Returns
    -------
    list of dict
        ``{"run", "dataset", "found", "changed_since_training", "radius_m", "n_evaluated_panoramas",
        "n_near_training", "n_training_panoramas"}`` per source; the counts are ``None`` where the
        dataset is not found or either side has no ``lat``/``lon`` (views without ``pano_id`` count
        one panorama each).
    """
    ev = _panoramas(evaluated)
    key = "pano_id" if "pano_id" in evaluated.columns else "view_id"
    out = []
    for src in training_sources(run_config, run_dir):
        row = {**src, "radius_m": float(radius_m), "n_evaluated_panoramas": int(evaluated[key].nunique()),
               "n_near_training": None, "n_training_panoramas": None}  # fmt: skip
        if src["found"] and ev is not None:
            path = Path(src["dataset"]) / "views.parquet"
            names = pq.read_schema(path).names
            columns = [c for c in ("view_id", "pano_id", "lat", "lon", "split") if c in names]
            views = pd.read_parquet(path, columns=columns)  # positions only: a country's views.parquet is large
            if "split" in views.columns:
                views = views[views["split"] == "train"]
            tr = _panoramas(views)
            if tr is not None:  # else not checked (no positions): the counts stay None and a warning says so
                row["n_training_panoramas"] = int(len(tr))
                row["n_near_training"] = _n_near(ev, tr, radius_m)
        out.append(row)
    return out


def _n_near(ev: pd.DataFrame, tr: pd.DataFrame, radius_m: float) -> int:
    """Evaluated panoramas with a training panorama within ``radius_m`` true metres (same position included)."""
    if ev.empty or tr.empty:
        return 0
    lat = np.concatenate([ev["lat"].to_numpy(np.float64), tr["lat"].to_numpy(np.float64)])
    lon = np.concatenate([ev["lon"].to_numpy(np.float64), tr["lon"].to_numpy(np.float64)])
    hit, _ = pairs_within_m(LocalFrame.around(lat, lon), tr["lat"], tr["lon"], radius_m,
                            query_lat=ev["lat"], query_lon=ev["lon"])
    return int(len(np.unique(hit)))


def overlap_warnings(overlap: list[dict[str, Any]]) -> list[str]:
    """One sentence per source that trained near the evaluated places, or could not be checked."""
    lines = []
    for o in overlap:
        if o["n_near_training"]:
            lines.append(f"{o['n_near_training']} of the {o['n_evaluated_panoramas']} evaluated panoramas lie within "
                         f"{o['radius_m']:g} m of a training panorama of {o['dataset']} (run {o['run']}): the model "
                         "was trained on these places")  # fmt: skip
        elif not o["found"]:
            what = f"dataset {o['dataset']}" if o["dataset"] else "its config"
            lines.append(f"training data of run {o['run']} not found ({what}): overlap with the evaluated places not checked")
        elif o["n_near_training"] is None:
            lines.append(f"overlap of the evaluated places with the training data of run {o['run']} ({o['dataset']}) "
                         "not checked: the evaluated or the training views have no lat/lon")
        if o.get("changed_since_training"):
            lines.append(f"dataset {o['dataset']} changed since run {o['run']} trained on it (its views.parquet hash "
                         "differs from the run's dataset_hash): the overlap is counted on its current train split, "
                         "which may not be the one the run trained on")
    return lines
