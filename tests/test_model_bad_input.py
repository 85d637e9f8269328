"""Review s21c: bad input to the model-side commands (train, evaluate, predict, export, models).

The rule under test (README, afford._errors): bad input is ONE line on stderr naming the file and the
problem, exit code 2, no traceback, and no partial output. Each test below failed on the code it was
written against; the cases that already behaved are listed in the review report, not here.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import warnings
from pathlib import Path

import pandas as pd
import pytest
import torch

from afford.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def trained_view(trained):
    """conftest's toy dataset and one-epoch run, and one of its views as an image to predict."""
    ds, run = trained
    image = run.parent / "view.jpg"
    shutil.copy(ds / "images" / "toy000000_0.jpg", image)
    return ds, run, image


def _copy_run(run: Path, dst: Path) -> Path:
    shutil.copytree(run, dst)
    return dst


def _edit_checkpoint(path: Path, edit) -> None:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    edit(ckpt)
    torch.save(ckpt, path)


def _one_error_line(argv: list, capsys) -> str:
    """Run the CLI; assert exit 2 and exactly one stderr line 'afford: error: ...' without a traceback."""
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except Exception as exc:  # what a user sees as a traceback
        pytest.fail(f"traceback instead of one error line: {type(exc).__name__}: {str(exc)[:300]}")
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("afford: error: "), err
    return lines[0]


def _drop_first_weight(ckpt: dict) -> None:
    del ckpt["model"][next(iter(ckpt["model"]))]


# --------------------------------------------------------------------------- checkpoints that do not fit


@pytest.mark.parametrize("command", ["predict", "export", "evaluate"])
def test_a_checkpoint_missing_a_weight_is_one_line_naming_it(trained_view, tmp_path, capsys, command):
    """best.pt whose state_dict lacks a tensor (a hand-pruned or foreign file): load_state_dict's
    RuntimeError escaped as a traceback from every command that loads a run."""
    ds, run, image = trained_view
    bad = _copy_run(run, tmp_path / "run")
    _edit_checkpoint(bad / "best.pt", _drop_first_weight)
    argv = {
        "predict": ["predict", bad, image],
        "export": ["export", bad, "--onnx", tmp_path / "m.onnx"],
        "evaluate": ["evaluate", bad, "--dataset", ds, "--out", tmp_path / "rep", "--resamples", "1000", "--no-figures"],
    }[command]
    line = _one_error_line(argv, capsys)
    assert "best.pt" in line
    assert not (tmp_path / "m.onnx").exists()
    assert not (tmp_path / "rep" / "metrics.json").exists()


def test_a_checkpoint_with_a_weight_this_version_does_not_know_is_one_line(trained_view, tmp_path, capsys):
    """A best.pt from a newer afford (an extra head's tensor): 'Unexpected key(s)' was a traceback."""
    _, run, image = trained_view
    bad = _copy_run(run, tmp_path / "run")

    def newer(ckpt):
        ckpt["config"]["afford_version"] = "99.0.0"
        ckpt["model"]["heads.future_task.weight"] = torch.zeros(2, 8)

    _edit_checkpoint(bad / "best.pt", newer)
    assert "best.pt" in _one_error_line(["predict", bad, image], capsys)


@pytest.mark.parametrize("key", ["epoch", "step"])
def test_a_checkpoint_without_its_epoch_or_step_is_one_line(trained_view, tmp_path, capsys, key):
    """load_checkpoint checks only 'model' and 'config'; load_run then read ckpt['epoch'] / ckpt['step']:
    KeyError traceback."""
    _, run, image = trained_view
    bad = _copy_run(run, tmp_path / "run")
    _edit_checkpoint(bad / "best.pt", lambda ckpt: ckpt.pop(key))
    assert "best.pt" in _one_error_line(["predict", bad, image], capsys)


def test_a_checkpoint_whose_model_entry_is_not_a_state_dict_is_one_line(trained_view, tmp_path, capsys):
    _, run, image = trained_view
    bad = _copy_run(run, tmp_path / "run")
    _edit_checkpoint(bad / "best.pt", lambda ckpt: ckpt.update(model=[1, 2, 3]))
    assert "best.pt" in _one_error_line(["predict", bad, image], capsys)


def test_resume_from_a_last_pt_without_optimizer_state_is_one_line_and_keeps_the_run(trained_view, tmp_path, capsys):
    """last.pt with weights but no 'optimizer' (e.g. saved by a notebook): KeyError traceback."""
    ds, run, _ = trained_view
    bad = _copy_run(run, tmp_path / "run")
    _edit_checkpoint(bad / "last.pt", lambda ckpt: ckpt.pop("optimizer"))
    before = hashlib.sha256((bad / "last.pt").read_bytes()).hexdigest()
    line = _one_error_line(["train", ds, "--out", bad, "--resume", "--input-size", "32", "--epochs", "2",
                            "--batch-size", "8", "--quiet"], capsys)
    assert "last.pt" in line
    assert hashlib.sha256((bad / "last.pt").read_bytes()).hexdigest() == before


def test_resume_from_a_last_pt_missing_a_weight_is_one_line(trained_view, tmp_path, capsys):
    ds, run, _ = trained_view
    bad = _copy_run(run, tmp_path / "run")
    _edit_checkpoint(bad / "last.pt", _drop_first_weight)
    assert "last.pt" in _one_error_line(["train", ds, "--out", bad, "--resume", "--input-size", "32", "--epochs", "2",
                                         "--batch-size", "8", "--quiet"], capsys)


def test_init_from_a_checkpoint_missing_a_weight_is_one_line_and_leaves_no_run(trained_view, tmp_path, capsys):
    ds, run, _ = trained_view
    bad = _copy_run(run, tmp_path / "src")
    _edit_checkpoint(bad / "best.pt", _drop_first_weight)
    out = tmp_path / "ft"
    line = _one_error_line(["train", ds, "--out", out, "--init-from", bad, "--input-size", "32", "--epochs", "1",
                            "--batch-size", "8", "--quiet"], capsys)
    assert "best.pt" in line
    assert not (out / "config.json").exists() and not (out / "last.pt").exists()


def test_a_plain_pickle_as_best_pt_is_one_stderr_line(trained_view, tmp_path, capsys):
    """torch.load's weights-only unpickler warns (two lines of UserWarning) before it fails, so the
    'one line' rule broke for a best.pt written with pickle.dump."""
    _, run, image = trained_view
    bad = _copy_run(run, tmp_path / "run")
    (bad / "best.pt").write_bytes(pickle.dumps({"model": {}, "config": {}}, protocol=4))
    # pytest captures warnings instead of printing them: a warning raised here is what the CLI prints to stderr
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        line = _one_error_line(["predict", bad, image], capsys)
    assert "best.pt" in line
    assert not caught, [f"{w.category.__name__}: {w.message}" for w in caught]


# --------------------------------------------------------------------------- config.json


def test_a_config_json_that_is_not_utf8_is_one_line(trained_view, tmp_path, capsys):
    """TrainConfig.load caught JSONDecodeError and TypeError only: UnicodeDecodeError was a traceback."""
    _, run, image = trained_view
    bad = _copy_run(run, tmp_path / "run")
    (bad / "config.json").write_bytes(b"\xff\xfe\x00\x00 not json")
    assert "config.json" in _one_error_line(["predict", bad, image], capsys)


def test_a_config_json_naming_a_model_this_version_lacks_names_the_file(trained_view, tmp_path, capsys):
    """A run from a newer afford (a model registered there, not here): the line read "unknown model
    'afford-net-v2'; available: ..." without the file, as if a --model option were wrong (predict has
    none). TrainConfig.__post_init__'s InputError is not given the path in from_dict/load."""
    _, run, image = trained_view
    bad = _copy_run(run, tmp_path / "run")
    cfg = json.loads((bad / "config.json").read_text())
    cfg["model"] = "afford-net-v2"
    (bad / "config.json").write_text(json.dumps(cfg))
    line = _one_error_line(["predict", bad, image], capsys)
    assert "config.json" in line and "afford-net-v2" in line


# --------------------------------------------------------------------------- afford models


@pytest.mark.parametrize("size", ["0", "-5"])
def test_models_refuses_a_non_positive_input_size(size, capsys):
    """`afford train --input-size 0` is refused (exit 2); `afford models --input-size 0` printed a table of
    '-' rows with input '0' / '-5' and exit 0."""
    line = _one_error_line(["models", "--input-size", size], capsys)
    assert "input" in line.lower() and size in line


# --------------------------------------------------------------------------- nothing left behind / nothing lost


def test_train_on_a_missing_dataset_creates_no_run_folder(tmp_path, capsys):
    """A mistyped dataset left a new, empty --out folder (holding .train.lock) behind: the folder is made
    and locked before the dataset is read. evaluate checks its inputs before it creates --out."""
    out = tmp_path / "runs" / "new"
    _one_error_line(["train", tmp_path / "no_such_dataset", "--out", out, "--input-size", "32", "--epochs", "1",
                     "--quiet"], capsys)
    assert not out.exists(), sorted(p.name for p in out.iterdir())


def test_evaluate_threshold_val_without_val_rows_fails_before_predicting(trained_view, tmp_path, capsys):
    """`--threshold val` on a dataset without val rows is knowable from views.parquet alone, but was
    checked only after the whole evaluated split had been predicted: exit 2 came with a new --out
    folder holding .partial/ chunks (and, on a real split, the minutes of prediction spent)."""
    ds, run, _ = trained_view
    d = tmp_path / "ds"
    shutil.copytree(ds, d, ignore=shutil.ignore_patterns(".cache"))
    views = pd.read_parquet(d / "views.parquet")
    views.loc[views["split"] == "val", "split"] = "train"
    views.to_parquet(d / "views.parquet", index=False)
    out = tmp_path / "rep"
    line = _one_error_line(["evaluate", run, "--dataset", d, "--out", out, "--threshold", "val", "--resamples", "1000",
                            "--no-figures"], capsys)
    assert "val" in line
    assert not out.exists(), sorted(p.name for p in out.rglob("*"))


def test_train_without_resume_does_not_overwrite_checkpoints_of_a_folder_without_config(trained_view, tmp_path, capsys):
    """A run folder whose config.json is gone (deleted, or best.pt copied in by hand) still holds a
    trained best.pt; `afford train` without --resume trained from scratch and wrote over it. The
    "already holds a training run" refusal looks at config.json only."""
    ds, run, _ = trained_view
    folder = _copy_run(run, tmp_path / "run")
    (folder / "config.json").unlink()
    before = hashlib.sha256((folder / "best.pt").read_bytes()).hexdigest()
    line = _one_error_line(["train", ds, "--out", folder, "--input-size", "32", "--epochs", "1", "--batch-size", "8",
                            "--seed", "5", "--quiet"], capsys)
    assert str(folder) in line
    assert hashlib.sha256((folder / "best.pt").read_bytes()).hexdigest() == before
