"""afford predict / afford export on small untrained runs written by hand (no training needed).

A run folder here is ``config.json`` plus ``best.pt`` with freshly initialised weights: enough for the
pipeline, which must behave the same whatever the weights are.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from afford._errors import InputError
from afford.cli import main
from afford.dataset.reader import decode_image, resize_images
from afford.evaluate.export import export_onnx
from afford.evaluate.predict import iter_predictions, predict_images
from afford.train import TrainConfig, load_run
from afford.train.run import build_model, save_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _write_run(root: Path, **config) -> Path:
    """An untrained run folder (``config.json`` + ``best.pt``); ``single_task`` writes one sub-run per task."""
    cfg = TrainConfig(**{"model": "afford-net", "input_size": 32, "augment": "none", "device": "cpu", **config})
    root.mkdir(parents=True)
    cfg.save(root / "config.json")
    if cfg.single_task:
        for task in cfg.tasks:
            _write_run(root / task, **{**config, "tasks": (task,), "single_task": False})
        return root
    torch.manual_seed(0)
    model = build_model(cfg)
    save_checkpoint(root / "best.pt", {"model": model.state_dict(), "config": cfg.to_dict(), "epoch": 0, "step": 0})
    return root


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return _write_run(tmp_path_factory.mktemp("run") / "run")


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """Five colour images of different sizes and formats (none at the run's 32 px)."""
    rng = np.random.default_rng(0)
    folder = tmp_path_factory.mktemp("images")
    paths = []
    for i, (w, h) in enumerate([(80, 60), (33, 90), (20, 20), (64, 64), (120, 45)]):
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        rgb[:, : w // 2, 0] = 255  # left half red in RGB: a BGR/RGB swap would change the input
        path = folder / f"im{i}.{'png' if i % 2 else 'jpg'}"
        cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths


# --------------------------------------------------------------------------- predict


def test_predict_pipeline_is_the_dataset_readers_for_images_of_any_size(run_dir, images):
    run = load_run(run_dir)
    rows = predict_images(run, images)
    want = run.predict(np.stack([resize_images(decode_image(p), 32) for p in images]))
    for i, row in enumerate(rows):
        assert row["path"] == str(images[i])
        for task in run.tasks:
            assert row[task] == pytest.approx(float(want[task][i]), abs=1e-6), task
        assert row["num_lanes_proba"] == pytest.approx(want["num_lanes_proba"][i].tolist(), abs=1e-6)


class _Recording:
    """A loaded run that records the batches it is asked to predict."""

    def __init__(self, run):
        self.run, self.batches = run, []
        self.tasks, self.input_size = run.tasks, run.input_size

    def predict(self, images, batch_size=64):
        self.batches.append(images.shape)
        return self.run.predict(images, batch_size=batch_size)


def test_predictions_are_made_in_bounded_chunks_of_resized_images(run_dir, images):
    """Thousands of full-size files must not all sit in memory at once: chunks, each already at 32 px."""
    run = load_run(run_dir)
    rec = _Recording(run)
    rows = list(iter_predictions(rec, images, chunk_images=2))
    assert rec.batches == [(2, 3, 32, 32), (2, 3, 32, 32), (1, 3, 32, 32)]
    whole = predict_images(run, images)  # one batch: equal up to float rounding of other batch sizes
    for row, ref in zip(rows, whole, strict=True):
        assert row.keys() == ref.keys() and row["path"] == ref["path"] and row["num_lanes"] == ref["num_lanes"]
        assert all(row[k] == pytest.approx(ref[k], abs=1e-5) for k in row if k not in ("path", "num_lanes"))


def test_predict_prints_the_documented_keys_and_only_the_runs_tasks(tmp_path, images, capsys):
    run = _write_run(tmp_path / "two", tasks=("heading_angle", "wrong_way"))
    assert main(["predict", str(run), *map(str, images[:2])]) == 0
    objs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [list(o) for o in objs] == [["path", "heading_angle", "wrong_way"]] * 2
    assert all(-180 < o["heading_angle"] <= 180 and 0 <= o["wrong_way"] <= 1 for o in objs)


def test_predict_refuses_a_batch_size_below_one_in_one_line(run_dir, images, capsys):
    assert main(["predict", str(run_dir), str(images[0]), "--batch-size", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("afford: error:") and "--batch-size must be >= 1, got 0" in err and "\n" not in err
    with pytest.raises(InputError, match="batch size must be >= 1"):
        list(iter_predictions(load_run(run_dir), images[:1], batch_size=0))


def test_predict_fails_on_a_bad_file_before_any_output(run_dir, images, tmp_path, capsys):
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\xff\xd8 not really a jpeg")
    assert main(["predict", str(run_dir), str(images[0]), str(junk)]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "junk.jpg: truncated or not a JPEG" in out.err
    junk.write_bytes(b"not an image at all")
    assert main(["predict", str(run_dir), str(images[0]), str(junk)]) == 2
    assert "junk.jpg: cannot decode image" in capsys.readouterr().err


def test_predict_a_missing_file_or_a_folder_is_one_line_naming_it(run_dir, images, tmp_path, capsys):
    assert main(["predict", str(run_dir), str(images[0]), str(tmp_path / "gone.jpg")]) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.strip() == f"afford: error: {tmp_path / 'gone.jpg'}: image not found"
    assert main(["predict", str(run_dir), str(images[0].parent)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"afford: error: {images[0].parent}: is a folder, not an image file; name the images in it (e.g. folder/*.jpg)"


# --------------------------------------------------------------------------- export


def _onnx_outputs(path: Path, x: np.ndarray) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(None, {"image": x}), strict=True))


def test_export_of_a_single_task_run_in_paper_mode_matches_pytorch(tmp_path, images):
    run_dir = _write_run(tmp_path / "single", tasks=("heading_angle", "num_lanes", "bike_lane"), single_task=True,
                         loss="paper")  # fmt: skip
    path = tmp_path / "single.onnx"
    check = export_onnx(load_run(run_dir), path)
    assert check["outputs"] == ["heading_angle", "num_lanes", "num_lanes_proba", "bike_lane"]
    pixels = np.stack([resize_images(decode_image(p), 32) for p in images])
    got = _onnx_outputs(path, pixels.astype(np.float32) / 255.0)
    want = load_run(run_dir).predict(pixels)
    assert got["num_lanes"].dtype == np.int64 and np.array_equal(got["num_lanes"], want["num_lanes"])
    for name in ("heading_angle", "bike_lane", "num_lanes_proba"):
        assert np.allclose(got[name], want[name], atol=1e-4), name


def test_export_to_a_folder_or_below_a_file_is_one_clear_line(run_dir, tmp_path, capsys):
    folder = tmp_path / "models"
    folder.mkdir()
    assert main(["export", str(run_dir), "--onnx", str(folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert "models: is a folder; give the .onnx file to write" in err and "\n" not in err
    (tmp_path / "afile").write_text("x")
    assert main(["export", str(run_dir), "--onnx", str(tmp_path / "afile" / "m.onnx")]) == 2
    assert "it is a file, not a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "models"] and not any(folder.iterdir())


def test_export_refuses_an_opset_the_exporter_cannot_write(run_dir, tmp_path, capsys):
    assert main(["export", str(run_dir), "--onnx", str(tmp_path / "m.onnx"), "--opset", "99"]) == 2
    err = capsys.readouterr().err.strip()
    assert "opset must be between 17 and" in err and "got 99" in err and "\n" not in err
    assert not (tmp_path / "m.onnx").exists()


def test_export_check_counts_a_nan_on_one_side_as_a_difference(run_dir, tmp_path, monkeypatch):
    """A NaN compares False with everything, so a plain ``max(diff) > tolerance`` lets it through."""
    import onnxruntime as ort

    real = ort.InferenceSession

    class NanOnDistance:
        def __init__(self, *a, **k):
            self.inner = real(*a, **k)

        def run(self, names, feeds):
            out = self.inner.run(names, feeds)
            i = names.index("distance_to_intersection")
            out[i] = np.full_like(out[i], np.nan)
            return out

    monkeypatch.setattr(ort, "InferenceSession", NanOnDistance)
    path = tmp_path / "nan.onnx"
    with pytest.raises(InputError, match=r"differs from PyTorch by inf .* on distance_to_intersection; nothing written"):
        export_onnx(load_run(run_dir), path)
    assert not path.exists() and not list(tmp_path.iterdir())


def test_predict_a_truncated_jpeg_is_refused_not_read_as_grey(run_dir, images, tmp_path, capsys):
    # OpenCV decodes a cut-short JPEG with a warning on stderr and grey in place of the missing rows.
    data = images[0].read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) // 2])
    assert cv2.imread(str(cut)) is not None  # what the old decode_image accepted
    with pytest.raises(InputError, match="cut.jpg: truncated or not a JPEG"):
        decode_image(cut)
    assert main(["predict", str(run_dir), str(images[0]), str(cut)]) == 2
    assert capsys.readouterr().out == ""
    trailer = tmp_path / "trailer.jpg"
    trailer.write_bytes(data + b"camera trailer after EOI")  # bytes after the end-of-image marker are fine
    assert np.array_equal(decode_image(trailer), decode_image(images[0]))


def test_predict_prints_non_finite_outputs_as_null(run_dir, images, monkeypatch, capsys):
    run = load_run(run_dir)
    real = type(run).predict

    def diverged(self, x, batch_size=64):
        out = real(self, x, batch_size=batch_size)
        out["heading_angle"] = np.full_like(out["heading_angle"], np.nan)
        out["distance_to_intersection"] = np.full_like(out["distance_to_intersection"], np.inf)
        return out

    monkeypatch.setattr(type(run), "predict", diverged)
    assert main(["predict", str(run_dir), str(images[0])]) == 0
    row = json.loads(capsys.readouterr().out)  # NaN / Infinity would not be JSON
    assert row["heading_angle"] is None and row["distance_to_intersection"] is None
    assert isinstance(row["wrong_way"], float)


@pytest.mark.parametrize("loss", ["default", "paper"])
def test_predict_prints_the_lanes_of_a_diverged_head_as_null(tmp_path, images, loss):
    run = load_run(_write_run(tmp_path / loss, tasks=("num_lanes", "wrong_way"), loss=loss))
    head = run.model.heads.layers["num_lanes"]
    with torch.no_grad():
        head[-1].bias.fill_(float("nan"))
    rows = predict_images(run, images[:2])
    assert [r["num_lanes"] for r in rows] == [None, None]
    assert all(r["num_lanes_proba"] == [None, None, None] and 0 <= r["wrong_way"] <= 1 for r in rows)
    json.dumps(rows, allow_nan=False)


def test_decoded_distances_are_never_negative():
    from afford.models import create_model

    for loss in ("default", "paper"):
        heads = create_model("afford-net", input_size=32, loss=loss).heads
        heads.set_target_stats(dist_mean_m=20.0, dist_std_m=10.0)
        out = {t: torch.zeros(4, 3) for t in heads.tasks}
        out["distance_to_intersection"] = torch.tensor([[-25.0], [-2.5], [0.0], [1.0]])
        pred = heads.decode(out)["distance_to_intersection"]
        assert (pred >= 0).all() and pred[0] == 0 and pred[-1] > 0, loss


@pytest.mark.parametrize("n_check", [0, 1])
def test_export_refuses_a_check_that_leaves_the_dynamic_batch_unchecked(run_dir, tmp_path, n_check):
    path = tmp_path / "m.onnx"
    with pytest.raises(InputError, match=rf"n_check must be >= 2 .*, got {n_check}"):
        export_onnx(load_run(run_dir), path, n_check=n_check)
    assert not path.exists()


def test_export_refuses_a_negative_tolerance_before_loading(run_dir, tmp_path, capsys):
    assert main(["export", str(run_dir), "--onnx", str(tmp_path / "m.onnx"), "--tolerance", "-1"]) == 2
    assert "tolerance must be >= 0, got -1" in capsys.readouterr().err


def test_atomic_outputs_get_the_umask_mode_not_mkstemps_0600(tmp_path):
    import os

    from afford import _io

    _io.write_json_atomic(tmp_path / "a.json", {"x": 1})
    with _io.atomic_open(tmp_path / "b.bin", "wb", durable=False) as f:
        f.write(b"x")
    for name in ("a.json", "b.bin"):
        assert (tmp_path / name).stat().st_mode & 0o777 == _io._FILE_MODE, name
    mask = os.umask(0)
    os.umask(mask)
    assert _io._FILE_MODE == 0o666 & ~mask
