"""afford.models: the registry, every model's forward, the paper's parameter count, heads and losses."""

from __future__ import annotations

import math
import re

import pytest
import torch

from afford._errors import InputError
from afford.label.affordances import BY_NAME, TASK_NAMES
from afford.models import (
    count_parameters,
    create_model,
    forward_gflops,
    head_dims,
    list_models,
    model_entry,
    model_stats,
)
from afford.models.heads import Heads

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("name", list_models())
@pytest.mark.parametrize("loss", ["default", "paper"])
def test_every_model_runs_forward(name, loss):
    torch.manual_seed(0)
    model = create_model(name, input_size=64, loss=loss)
    x = torch.rand(3, 3, 64, 64)
    for mode in (model.train, model.eval):
        mode()
        out = model(x)
        assert set(out) == set(TASK_NAMES)
        for task, dim in head_dims(TASK_NAMES, loss).items():
            assert out[task].shape == (3, dim)
            assert torch.isfinite(out[task]).all()
    pred = model.decode(out)
    assert pred["num_lanes"].dtype == torch.int64 and set(pred["num_lanes"].tolist()) <= {1, 2, 3}
    assert pred["num_lanes_proba"].shape == (3, 3)


def test_model_of_one_task_has_one_head():
    model = create_model("afford-net", tasks="bike_lane", input_size=64)
    assert model.tasks == ("bike_lane",)
    assert set(model(torch.rand(2, 3, 64, 64))) == {"bike_lane"}


@pytest.mark.parametrize("shape", [(2, 3, 48, 48), (2, 3, 64, 48), (2, 1, 64, 64), (3, 64, 64)])
def test_an_image_of_the_wrong_shape_is_refused_naming_the_expected_one(shape):
    model = create_model("paper", tasks=("wrong_way",), input_size=64)
    with pytest.raises(InputError, match=re.escape(f"model 'paper' takes images (N, 3, 64, 64), got {shape}; resize")):
        model(torch.zeros(shape))


def test_paper_model_has_exactly_the_papers_parameter_count():
    with torch.device("meta"):  # shapes only: counting needs no memory or initialisation
        model = create_model("paper", tasks=("wrong_way",), input_size=227, loss="paper")
    assert count_parameters(model) == 214_127_169


def test_paper_model_layers_follow_section_iv():
    model = create_model("paper", tasks=("wrong_way",), input_size=64, loss="paper")
    convs = [m for m in model.trunk if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [96, 256, 384, 384, 256]
    assert all(c.kernel_size == (3, 3) and c.stride == (1, 1) and c.padding == (1, 1) for c in convs)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d | torch.nn.BatchNorm2d)]
    assert len(bns) == 5 and all(b.momentum == 0.01 and b.eps == 1e-3 for b in bns)
    assert not any(isinstance(m, torch.nn.Dropout) for m in model.modules())
    # L2 on the 5 conv + 3 dense kernels only (not the output layer, biases or BatchNorm)
    assert len(model.kernel_parameters()) == 8


def test_flop_count_matches_the_layer_arithmetic():
    # paper at 227: conv MACs (H*W*Cout*Cin*9 per layer) + dense MACs, 2 FLOPs each
    sides, chans = [227, 113, 56, 27, 13], [3, 96, 256, 384, 384, 256]
    macs = sum(s * s * chans[i + 1] * chans[i] * 9 for i, s in enumerate(sides))
    macs += 13 * 13 * 256 * 4096 + 2 * 4096 * 4096 + 4096
    stats = model_stats("paper", tasks=("wrong_way",), loss="paper")
    assert stats.gflops == pytest.approx(2 * macs / 1e9, rel=1e-3)
    small = create_model("afford-net", input_size=64)
    assert 0 < forward_gflops(small) < stats.gflops / 100


@pytest.mark.parametrize("name", list_models())
def test_flops_at_another_input_size_are_those_of_the_model_built_at_that_size(name):
    """The dense layer after the flatten fits one input size; asking for another must not run the model at it."""
    with torch.device("meta"):
        model = create_model(name, tasks=("wrong_way",), input_size=96)
    for size in (model_entry(name).min_input_size, 64, 160):
        assert forward_gflops(model, size) == model_stats(name, tasks=("wrong_way",), input_size=size).gflops, size
    assert model.input_size == 96 and model.training
    with pytest.raises(InputError, match=r"input size 20 is too small for model"):
        forward_gflops(model, 20)


def test_flops_at_another_input_size_keep_the_factory_arguments():
    narrow = {"widths": (16, 32, 64, 96), "stem": 12}
    small = create_model("afford-net", input_size=64, **narrow)
    with torch.device("meta"):
        at_128 = create_model("afford-net", input_size=128, **narrow)
    assert forward_gflops(small, 128) == forward_gflops(at_128) < forward_gflops(create_model("afford-net"))


def test_unknown_model_lists_the_available_ones():
    with pytest.raises(InputError, match=r"unknown model 'resnet9000'; available: .*paper.*afford-net|unknown model 'resnet9000'; available: .*afford-net.*paper"):
        create_model("resnet9000")


def test_unknown_task_and_loss_are_refused():
    with pytest.raises(InputError, match=r"unknown task 'lane_colour'"):
        create_model("afford-net", tasks="heading_angle,lane_colour")
    with pytest.raises(InputError, match=r"unknown loss mode 'l7'"):
        create_model("afford-net", loss="l7")


# ----------------------------------------------------------------------------- heads and losses


def _targets(task: str, n: int, gen: torch.Generator) -> torch.Tensor:
    kind = BY_NAME[task].kind
    if kind == "angle":
        return torch.rand(n, generator=gen) * 360.0 - 180.0
    if kind == "regression":
        return torch.rand(n, generator=gen) * 26.0 + 4.0
    if kind == "ordinal":
        return torch.randint(1, 4, (n,), generator=gen).float()
    return torch.randint(0, 2, (n,), generator=gen).float()


KIND_TASKS = ["heading_angle", "distance_to_intersection", "num_lanes", "bike_lane"]  # one per kind


@pytest.mark.parametrize("loss", ["default", "paper"])
@pytest.mark.parametrize("task", KIND_TASKS)
def test_a_few_steps_lower_the_loss(task, loss):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    model = create_model("afford-net", tasks=(task,), input_size=32, loss=loss)
    x = torch.rand(16, 3, 32, 32, generator=gen)
    y = {task: _targets(task, 16, gen)}
    k = {task: torch.ones(16, dtype=torch.bool)}
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(25):
        value = model.loss(model(x), y, k)[task]
        opt.zero_grad()
        value.backward()
        opt.step()
        losses.append(float(value.detach()))
    assert losses[-1] < 0.7 * losses[0]


@pytest.mark.parametrize("loss", ["default", "paper"])
@pytest.mark.parametrize("garbage", [1e9, float("nan"), -float("inf")])
def test_masked_targets_change_neither_loss_nor_gradients(loss, garbage):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2)
    heads = Heads(8, TASK_NAMES, loss, hidden=4)
    feats = torch.randn(10, 8, generator=gen)
    targets = {t: _targets(t, 10, gen) for t in TASK_NAMES}
    known = {t: torch.rand(10, generator=gen) > 0.4 for t in TASK_NAMES}
    poisoned = {t: torch.where(known[t], v, torch.full_like(v, garbage)) for t, v in targets.items()}

    def loss_and_grads(tg):
        heads.zero_grad()
        values = heads.loss(heads(feats), tg, known)
        sum(values.values()).backward()
        return values, [p.grad.clone() for p in heads.parameters()]

    clean_l, clean_g = loss_and_grads(targets)
    bad_l, bad_g = loss_and_grads(poisoned)
    for t in TASK_NAMES:
        assert torch.isfinite(clean_l[t])
        assert torch.equal(clean_l[t], bad_l[t]), t
    assert all(torch.equal(a, b) for a, b in zip(clean_g, bad_g, strict=True))


def test_a_task_with_no_known_label_contributes_zero():
    heads = Heads(4, ("heading_angle",), "default")
    out = heads(torch.randn(3, 4))
    value = heads.loss(out, {"heading_angle": torch.full((3,), float("nan"))}, {"heading_angle": torch.zeros(3, dtype=torch.bool)})
    assert float(value["heading_angle"].detach()) == 0.0


def test_heading_loss_is_wrap_aware_and_decodes_on_the_circle():
    heads = Heads(1, ("heading_angle",), "default")
    angles = torch.tensor([179.0, -179.0, 0.0, 90.0, -90.0, 180.0])
    rad = torch.deg2rad(angles)
    out = {"heading_angle": torch.stack([torch.sin(rad), torch.cos(rad)], 1)}
    decoded = heads.decode(out)["heading_angle"]
    assert torch.allclose(decoded[:5], angles[:5], atol=1e-4)
    assert decoded[5] == pytest.approx(180.0, abs=1e-4) and (decoded > -180.0).all() and (decoded <= 180.0).all()
    # predicting 179 for a label of -179 is a 2 degree error, not 358
    near = heads.loss({"heading_angle": out["heading_angle"][:1]}, {"heading_angle": torch.tensor([-179.0])},
                      {"heading_angle": torch.ones(1, dtype=torch.bool)})["heading_angle"]  # fmt: skip
    assert float(near) == pytest.approx((2 * math.sin(math.radians(1.0))) ** 2, rel=1e-3)


def test_decoding_to_label_units():
    heads = Heads(1, ("distance_to_intersection", "num_lanes", "wrong_way"), "default")
    heads.set_target_stats(dist_mean_m=12.0, dist_std_m=5.0)
    out = {
        "distance_to_intersection": torch.tensor([[0.0], [1.0]]),
        "num_lanes": torch.tensor([[5.0, 0.0, 0.0], [0.0, 0.0, 5.0]]),
        "wrong_way": torch.tensor([[0.0], [100.0]]),
    }
    pred = heads.decode(out)
    assert pred["distance_to_intersection"].tolist() == [12.0, 17.0]
    assert pred["num_lanes"].tolist() == [1, 3]
    assert torch.allclose(pred["num_lanes_proba"].sum(1), torch.ones(2))
    assert pred["wrong_way"].tolist() == [0.5, 1.0]
    paper = Heads(1, ("heading_angle", "num_lanes"), "paper")
    pp = paper.decode({"heading_angle": torch.tensor([[190.0], [-30.0]]), "num_lanes": torch.tensor([[0.2], [2.6]])})
    assert pp["heading_angle"].tolist() == pytest.approx([-170.0, -30.0])
    assert pp["num_lanes"].tolist() == [1, 3]


def test_paper_lanes_of_a_diverged_output_decode_to_nan_probabilities_not_a_crash():
    heads = Heads(1, ("num_lanes",), "paper")
    pred = heads.decode({"num_lanes": torch.tensor([[float("nan")], [float("inf")], [-float("inf")], [2.2]])})
    assert pred["num_lanes_proba"][:3].isnan().all()
    assert pred["num_lanes_proba"][3].tolist() == [0.0, 1.0, 0.0] and pred["num_lanes"][3] == 2
    assert set(pred["num_lanes"].tolist()) <= {1, 2, 3}


def test_lanes_decode_to_the_median_which_minimises_the_expected_absolute_error():
    heads = Heads(1, ("num_lanes",), "default")
    proba = torch.tensor([[0.45, 0.35, 0.20], [0.20, 0.35, 0.45], [0.60, 0.10, 0.30], [0.10, 0.30, 0.60],
                          [0.50, 0.00, 0.50], [0.30, 0.25, 0.45]])  # fmt: skip
    pred = heads.decode({"num_lanes": proba.log()})
    assert pred["num_lanes"].tolist() == [2, 2, 1, 3, 1, 2]
    classes = torch.tensor([1.0, 2.0, 3.0])
    expected_abs_err = (proba[:, None, :] * (classes[None, :, None] - classes[None, None, :]).abs()).sum(-1)
    best = expected_abs_err.min(dim=1).values
    chosen = expected_abs_err.gather(1, (pred["num_lanes"] - 1)[:, None])[:, 0]
    assert torch.allclose(chosen, best)  # no other class has a lower expected absolute error


def test_label_smoothing_caps_confidence_at_its_optimum():
    """With eps, the loss is minimal (zero gradient) at probability 1 - eps/2 (binary) and 1 - 2 eps/3 (lanes), not at 1."""
    eps = 0.1
    heads = Heads(4, ("num_lanes", "wrong_way"), "default")
    p = 1 - eps / 2
    probs = torch.tensor([[eps / 3, eps / 3, 1 - 2 * eps / 3]])
    out = {"wrong_way": torch.tensor([[math.log(p / (1 - p))]], requires_grad=True),
           "num_lanes": probs.log().clone().requires_grad_(True)}  # fmt: skip
    targets = {"wrong_way": torch.tensor([1.0]), "num_lanes": torch.tensor([3.0])}
    known = {"wrong_way": torch.tensor([True]), "num_lanes": torch.tensor([True])}
    losses = heads.loss(out, targets, known, label_smoothing=eps)
    sum(losses.values()).backward()
    assert out["wrong_way"].grad.abs().max() < 1e-5 and out["num_lanes"].grad.abs().max() < 1e-5
    # Without smoothing the same confident-but-right outputs are still pushed further.
    plain = heads.loss({k: v.detach().requires_grad_(True) for k, v in out.items()}, targets, known)
    assert plain["wrong_way"] < losses["wrong_way"]
