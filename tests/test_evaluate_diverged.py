"""A diverged lanes head is refused by evaluate, as a diverged head of any other task is (found by a review)."""

from __future__ import annotations

import pytest
import torch

from afford._errors import InputError
from afford.dataset.synthetic import make_toy_dataset
from afford.evaluate import EvaluateConfig, evaluate
from afford.train import load_run
from test_predict_export import _write_run

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", 160, seed=3, size=32)


# --------------------------------------------------------------------------- a diverged lanes head


@pytest.mark.parametrize("loss", ["default", "paper"])
def test_a_diverged_lanes_head_is_refused_not_scored_as_one_lane_everywhere(tmp_path, toy, loss):
    # A diverged heading / distance / binary head gives NaN predictions, and evaluate refuses them
    # ("predictions of ... are not finite"). A diverged lanes head gives NaN probabilities, which the
    # decoder turns into class 1 for every view (predict prints it as null for that reason); evaluate
    # checks only the class, so it scores "1 lane everywhere" as if the model had answered it.
    run = load_run(_write_run(tmp_path / "run", tasks=("num_lanes", "wrong_way"), loss=loss))
    with torch.no_grad():
        run.model.heads.layers["num_lanes"][-1].bias.fill_(float("nan"))
    try:
        metrics = evaluate(run, toy, out=tmp_path / "rep", config=EvaluateConfig(n_resamples=1000, figures=False))
    except InputError as exc:
        assert "num_lanes" in str(exc)
        return
    res = metrics["tasks"]["num_lanes"]
    pytest.fail(f"a NaN lanes head was scored: MAE {res['metrics']['mae_lanes']['model']['value']}, "
                f"confusion {res['confusion_matrix']['model']}")
