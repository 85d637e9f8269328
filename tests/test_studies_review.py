"""Review s21, evaluation studies: human answers, training-overlap checks, resumable predictions.

Each test fails on the code as reviewed because of the bug it names, and should pass once it is fixed.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from afford._errors import InputError
from afford.evaluate import read_human

# --------------------------------------------------------------------------- human answers (read_human)


def test_read_human_keeps_view_ids_when_every_row_ends_in_a_comma(tmp_path):
    # A CSV whose data rows all end in a delimiter (a common export style) has one field more per row
    # than its header. pandas then silently takes the first column as the index: view_id gets the
    # heading answers, heading_angle the intersection answers, intersection_ahead nothing. No error,
    # and `afford evaluate --human` then matches no view (or the wrong answers to the wrong task).
    p = tmp_path / "human.csv"
    p.write_text("view_id,heading_angle,intersection_ahead\np1,10,1,\np2,20,0,\n")
    try:
        df = read_human(p)
    except InputError:
        return  # refusing the file with one clear error is a fix too
    assert list(df.index) == ["p1", "p2"]
    assert df["heading_angle"].tolist() == [10.0, 20.0]
    assert df["intersection_ahead"].tolist() == [1.0, 0.0]


def test_read_human_names_the_files_line_after_a_blank_line(tmp_path):
    # The docstring (and docs/evaluate.md) promise "an error naming the file and line"; pandas skips
    # blank lines, so the row index + 2 is not the line any more. Line 5 holds the bad value here.
    p = tmp_path / "human.csv"
    p.write_text("view_id,heading_angle,intersection_ahead\np1,10,1\n\np2,20,0\np3,30,7\n")
    assert p.read_text().splitlines()[4] == "p3,30,7"
    with pytest.raises(InputError, match=r"human\.csv:5: bad intersection_ahead value '7'"):
        read_human(p)


# --------------------------------------------------------------------------- training overlap


def test_training_overlap_measures_true_metres_for_a_country_wide_training_set():
    # An evaluated panorama 29 m (on the ellipsoid) from a training panorama lies within the 30 m
    # radius. With a training set that spans the country (SF and New York), the transverse Mercator
    # frame centred between them stretches distances in SF by ~5.5 %, so 29 m reads 30.6 m and the
    # overlap is missed. afford.dataset.split corrects exactly this (geodesic re-check); overlap does not.
    from pyproj import Geod

    from afford.evaluate.overlap import _n_near

    geod = Geod(ellps="WGS84")
    lat0, lon0 = 37.77, -122.42
    lon1, lat1, _ = geod.fwd(lon0, lat0, 90.0, 29.0)
    _, _, d = geod.inv(lon0, lat0, lon1, lat1)
    assert d == pytest.approx(29.0, abs=1e-6)  # the independent reference distance
    ev = pd.DataFrame({"lat": [lat1], "lon": [lon1]})
    near_only = pd.DataFrame({"lat": [lat0], "lon": [lon0]})
    assert _n_near(ev, near_only, 30.0) == 1  # the same pair, SF alone: found
    country = pd.DataFrame({"lat": [lat0, 40.71], "lon": [lon0, -74.0]})  # plus a training panorama in New York
    assert _n_near(ev, country, 30.0) == 1


# --------------------------------------------------------------------------- resumable predictions


def test_prediction_chunks_without_their_key_are_not_reused(tmp_path, monkeypatch):
    # .partial/meta.json says which checkpoint/dataset the chunks were predicted with. A kill inside
    # shutil.rmtree(.partial) (evaluate's final cleanup, or the stale-key cleanup) can remove meta.json
    # before the chunk files. The next evaluation into that folder then writes ITS key as meta.json and
    # reuses the orphaned chunks of the other checkpoint whenever their view_ids match: stale predictions.
    import afford.evaluate.predict as P
    from afford.evaluate import _predict_split

    rows = pd.DataFrame({"view_id": [f"v{i}" for i in range(4)], "image": [f"images/v{i}.jpg" for i in range(4)]})
    out = tmp_path / "rep"
    partial = out / ".partial"
    partial.mkdir(parents=True)
    with open(partial / "chunk_000000.npz", "wb") as f:  # left by an evaluation of another checkpoint
        np.savez(f, view_id=rows["view_id"].to_numpy(dtype=str), heading_angle=np.full(4, -99.0))
    monkeypatch.setattr(P, "read_images", lambda paths, **kw: [np.zeros((8, 8, 3), np.uint8) for _ in paths])
    monkeypatch.setattr(P, "stack_for_run", lambda run, images: np.zeros((len(images), 3, 8, 8), np.float32))
    monkeypatch.setattr(P, "predict_arrays", lambda run, batch, batch_size=64: {"heading_angle": np.full(len(batch), 5.0)})
    key = {"checkpoint_sha256": "new", "views_sha256": "v", "split": "test"}
    preds = _predict_split(object(), rows, tmp_path, out, key=key, batch_size=8)
    assert json.loads((partial / "meta.json").read_text()) == key
    assert preds["heading_angle"].tolist() == [5.0] * 4  # predicted with this checkpoint, not -99 from the orphan


# --------------------------------------------------------------------------- pooled cross-validation


def _fold_report(root, i, k, split, rng, n_pano=12, vpp=2):
    """A report folder as `afford evaluate` writes it (heading angle only), for fold ``i`` of ``k``."""
    from afford.evaluate.metrics import BootstrapConfig, evaluate_task, fit_baseline

    n = n_pano * vpp
    pano = np.repeat([f"f{i}p{j}" for j in range(n_pano)], vpp)
    true = rng.uniform(-180, 180, n)
    pred = true + rng.normal(0, 20, n)
    preds = pd.DataFrame({"view_id": [f"{p}_{v}" for p, v in zip(pano, np.tile(range(vpp), n_pano), strict=True)],
                          "pano_id": pano, "heading_angle_true": true, "heading_angle_pred": pred})
    train = pd.DataFrame({"status": "ok", "heading_angle_deg": rng.normal(0, 40, 50)})
    res = evaluate_task("heading_angle", true, pred, fit_baseline(train, "heading_angle"), groups=pano,
                        boot=BootstrapConfig(1000, 0, 0.95, "auto"))
    res.update(n_unknown=0, n_not_applicable=0)
    metrics = {
        "afford_version": "x", "command": "afford evaluate ...", "split": split, "config": {"confidence": 0.95},
        "bootstrap": "pano", "run": {"path": f"run{i}", "config": {"model": "afford-net"}, "tasks": ["heading_angle"],
                                     "input_size": 64, "epoch": 1},
        "dataset": {"path": f"cv/f{i}", "views_sha256": f"sha{i}",
                    "split_config": {"by": "longitude", "folds": k, "fold": i, "seed": 0, "block_m": 250.0,
                                     "buffer_m": 30.0, "reverse": False, "val_fraction": 0.1, "copy_of": "/ds"}},
        "tasks": {"heading_angle": res}, "thresholds": {}, "training_overlap": [],
    }
    d = root / f"rep{i}"
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps(metrics))
    preds.to_parquet(d / "predictions.parquet", index=False)
    return d


def test_pooled_val_splits_do_not_claim_to_score_the_whole_map(tmp_path):
    # The K val splits of `afford split --folds K` are disjoint (each is the strip next to its test strip),
    # so pool-folds accepts K reports of `--split val`; its report then says "every panorama outside
    # the buffers is scored once", true of the K test splits only: the val sides hold val_fraction of the map.
    from afford.evaluate.crossval import PoolConfig, pool_folds

    rng = np.random.default_rng(0)
    reports = [_fold_report(tmp_path, i, 2, "val", rng) for i in range(2)]
    pooled = pool_folds(reports, out=tmp_path / "cv", config=PoolConfig(n_resamples=1000))
    assert pooled["split"] == "val"
    text = (tmp_path / "cv" / "report.md").read_text()
    assert "every panorama outside the buffers is scored once" not in text
