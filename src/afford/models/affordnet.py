"""``afford-net``: our cheap multi-task network (design and measurements below).

Trunk: a 3x3 stride-2 stem, then four stages of ResNet basic blocks (two 3x3 conv + BN + ReLU with an
identity or 1x1 projection shortcut), each stage halving the resolution, so a 128x128 input ends as a
4x4 map. Position matters for these tasks (the vanishing point's column gives the heading angle, the
crossing's row its distance), so the map is NOT globally pooled: a 1x1 conv squeezes it to a few
channels that are flattened into a shared 256-wide layer; each task then has its own small head
(Linear 64 + ReLU + output).

How it was chosen (``bench/design_afford_net.py``): every candidate trained under one protocol on
``make_toy_dataset(1200, seed=7, size=128)`` (RMSprop lr 1e-3, batch 32, 15 epochs, no augmentation,
fp32, seed 0), best-by-val checkpoint scored on the TEST split:

=========================  ======  =====  =====  =====  =====  =====  =====  ======
candidate                  HA deg  ID m   NL     DH     IA     WW     BL     GFLOPs
=========================  ======  =====  =====  =====  =====  =====  =====  ======
trivial baseline           45.7    6.77   0.33   0.88   0.57   0.78   0.75
**afford-net, 128 px**     3.4     1.62   0.98   1.00   0.99   1.00   0.97   0.118
afford-net, 64 px          8.9     2.99   0.94   0.99   0.93   0.97   0.92   0.030
global-average-pool head   6.8     1.43   0.98   0.99   0.96   0.98   0.99   0.117
2 blocks per stage         5.2     1.28   1.00   0.99   1.00   0.99   0.99   0.252
half width                 3.1     2.07   0.96   1.00   0.96   1.00   0.97   0.036
seff-alexnet, 64 px        10.6    6.20   0.89   0.96   0.60   0.98   0.75   0.115
paper, 64 px               33.0    11.05  0.41   0.88   0.45   0.97   0.75   1.077
paper, 64 px, lr 1e-4      73.4    6.99   0.32   0.12   0.44   0.78   0.75   1.077
=========================  ======  =====  =====  =====  =====  =====  =====  ======

(HA/ID: mean absolute error, heading on the circle; the rest accuracy.) Keeping the spatial layout
halves the heading error of global pooling; 128 px beats 64 px everywhere; doubling the depth costs
2.1x the FLOPs for mixed gains; half width loses on distance, lanes and crossings. With few steps per
epoch the ``paper`` network's BatchNorm running statistics (Keras momentum 0.99) lag its weights and
its eval-mode validation loss explodes, so on this toy it stays near the baseline at both learning
rates; the comparison says afford-net is at least as accurate here, not that ``paper`` cannot learn.
One seed per row; over seeds 0-2 afford-net's heading error was 3.1-7.4 deg in fp32 and 4.2-5.5 deg
with bf16 autocast (distance 1.6-2.6 m vs 1.5-2.0 m): no systematic cost of the bf16 CPU path.

Speed (``bench/bench_train.py``, a 2-core Intel Xeon VM with AMX, batch 32 vs 8): afford-net trains
183 images/s eager (362 with channels_last + bf16), ``paper`` at 227 px 1.6 (3.0): 114x (120x)
faster; forward 0.118 vs 14.1 GFLOPs per image; 1.1 M vs 214 M parameters.
"""

from __future__ import annotations

from torch import nn

from afford.models._base import AffordanceModel, pooled_size
from afford.models._registry import register_model
from afford.models.heads import Heads


class _Block(nn.Module):
    """ResNet basic block: conv3x3(stride) BN ReLU conv3x3 BN, plus shortcut, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
        )  # fmt: skip
        self.short = (
            nn.Identity()
            if stride == 1 and cin == cout
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))
        )
        self.act = nn.ReLU(inplace=True)

    def forward(self, x):
        return self.act(self.body(x) + self.short(x))


def build_trunk(
    input_size: int,
    *,
    widths: tuple[int, ...] = (32, 64, 128, 192),
    depths: tuple[int, ...] = (1, 1, 1, 1),
    stem: int = 24,
    squeeze: int = 32,
    pool: str = "flatten",
    features: int = 256,
) -> tuple[nn.Module, int]:
    """The afford-net trunk and its feature length; ``pool`` is ``flatten`` (keeps position) or ``gap``."""
    layers: list[nn.Module] = [nn.Conv2d(3, stem, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(stem), nn.ReLU(inplace=True)]
    side, cin = pooled_size(input_size, 3, 2, 1), stem
    for w, d in zip(widths, depths, strict=True):
        for i in range(d):
            layers.append(_Block(cin, w, 2 if i == 0 else 1))
            cin = w
        side = pooled_size(side, 3, 2, 1)
    if pool == "gap":
        layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten()]
        flat = cin
    else:
        layers += [nn.Conv2d(cin, squeeze, 1, bias=False), nn.BatchNorm2d(squeeze), nn.ReLU(inplace=True), nn.Flatten()]
        flat = squeeze * side * side
    layers += [nn.Linear(flat, features), nn.BatchNorm1d(features), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers), features


@register_model("afford-net", input_size=128, note="ours: small ResNet, keeps position, 128 px")
def afford_net(*, tasks: tuple[str, ...], input_size: int, loss: str, **trunk_kwargs) -> AffordanceModel:
    """Our multi-task network: small ResNet trunk at 128 px, flattened 4x4 map, one small head per task."""
    trunk, features = build_trunk(input_size, **trunk_kwargs)
    model = AffordanceModel(
        name="afford-net", trunk=trunk, heads=Heads(features, tasks, loss, hidden=64), input_size=input_size, l2_heads=True
    )
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
    return model
