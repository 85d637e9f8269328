"""Training throughput and inference latency of every model on this CPU: eager vs the optimized path.

For each registered model at its native input size:

* ``eager``: what a user gets from plain PyTorch, fp32, NCHW (contiguous) tensors;
* ``optimized``: the project's path: training in channels_last with bf16 autocast where the CPU has
  native bf16 (``afford train`` does the same, see ``afford.train.loop._cpu_fast_path``), and
  inference through onnxruntime (the model exported to ONNX, all graph optimisations on).

Training = forward + masked multi-task loss + backward + RMSprop step on random images (7 tasks),
median over a few steps after one warm-up step. Latency = median wall time of one forward pass of
batch 1 and batch 32 (``torch.no_grad``, eval mode). The paper model (~7 GMAC per image forward)
only gets a handful of steps. Every number printed is measured in this run.

``torch.compile`` is not in the CPU fast path: measured on this 2-core CPU (afford-net, batch 32),
compiled training ran 64 (fp32) / 108 (bf16) images/s against 437 for eager channels_last + bf16,
after a 52 s first step; ``--compile`` stays available for CUDA.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.table import Table

from afford.label.affordances import TASK_NAMES
from afford.models import create_model, list_models
from afford.train.loop import _cpu_fast_path  # the exact settings afford train uses on this CPU

# (train batch, train steps, latency repeats) per model, full / quick
PLAN = {
    "afford-net": {"full": (32, 8, 20), "quick": (32, 3, 5)},
    "seff-alexnet": {"full": (16, 4, 5), "quick": (8, 1, 2)},
    "paper": {"full": (8, 3, 3), "quick": (2, 1, 1)},
}
QUICK_SKIP_ONNX = {"paper"}  # exporting 214 M parameters alone takes longer than a quick run may


def _targets(n: int):
    gen = torch.Generator().manual_seed(0)
    targets = {
        "heading_angle": torch.rand(n, generator=gen) * 60 - 30,
        "distance_to_intersection": torch.rand(n, generator=gen) * 26 + 4,
        "num_lanes": torch.randint(1, 4, (n,), generator=gen).float(),
    }
    for t in TASK_NAMES:
        targets.setdefault(t, torch.randint(0, 2, (n,), generator=gen).float())
    return targets, {t: torch.ones(n, dtype=torch.bool) for t in TASK_NAMES}


def train_rate(name: str, size: int, batch: int, steps: int, *, channels_last: bool, bf16: bool) -> float:
    """Training images per second (median step time over ``steps`` after one warm-up step)."""
    torch.manual_seed(0)
    model = create_model(name, input_size=size).train()
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = model.to(memory_format=fmt)
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4, alpha=0.9, eps=1e-7)
    x = torch.rand(batch, 3, size, size).contiguous(memory_format=fmt)
    y, k = _targets(batch)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(x)
        loss = sum(model.loss(out, y, k).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return batch / float(np.median(times[1:]))


def torch_latency_ms(model: torch.nn.Module, size: int, batch: int, repeats: int) -> float:
    x = torch.rand(batch, 3, size, size)
    with torch.no_grad():
        model(x)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(x)
            times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


class _Tuple(torch.nn.Module):
    """ONNX wants a tuple of outputs: the model's dict in task order."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x):
        out = self.model(x)
        return tuple(out[t] for t in self.model.tasks)


def ort_latency_ms(model: torch.nn.Module, size: int, batches: tuple[int, ...], repeats: int) -> dict[int, float]:
    """Median latency per batch size through onnxruntime (legacy TorchScript exporter, dynamic batch)."""
    import warnings

    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and constant-folding notes
        path = Path(tmp) / "model.onnx"
        torch.onnx.export(_Tuple(model), (torch.rand(1, 3, size, size),), str(path), dynamo=False,
                          input_names=["image"], dynamic_axes={"image": {0: "n"}}, opset_version=17)  # fmt: skip
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = torch.get_num_threads()
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        out = {}
        for b in batches:
            x = np.random.default_rng(0).random((b, 3, size, size), dtype=np.float32)
            sess.run(None, {"image": x})
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                sess.run(None, {"image": x})
                times.append(time.perf_counter() - t0)
            out[b] = 1000 * float(np.median(times))
    return out


def run(console, quick: bool) -> None:
    """Print the table (``quick``: fewer steps and repeats, about a minute)."""
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    plan_key = "quick" if quick else "full"
    # Every core, whatever an earlier benchmark in this process left behind (one run of `make bench`
    # ended up with 1 intra-op thread after the crop/dataset benchmarks' OpenCV work).
    torch.set_num_threads(os.cpu_count() or 1)
    cl, bf16 = _cpu_fast_path()
    fast = f"{'channels_last' if cl else 'NCHW'}{' + bf16 autocast' if bf16 else ''} (train); onnxruntime (latency)"
    table = Table(title=f"train / infer on this CPU ({os.cpu_count()} cores, {torch.get_num_threads()} threads)",
                  caption=f"eager = fp32 NCHW PyTorch; fast = {fast}; x = speed-up over eager")  # fmt: skip
    for col in ("model", "px", "path", "batch", "train img/s", "x", "b1 ms", "b32 ms", "x b32"):
        table.add_column(col, justify="left" if col in ("model", "path") else "right", no_wrap=col == "model")
    load_before = os.getloadavg()[0]
    rates: dict[tuple[str, str], float] = {}
    for name in list_models():
        if name not in PLAN:
            continue
        batch, steps, repeats = PLAN[name][plan_key]
        model = create_model(name).eval()
        size = model.input_size
        eager_rate = train_rate(name, size, batch, steps, channels_last=False, bf16=False)
        fast_rate = train_rate(name, size, batch, steps, channels_last=cl, bf16=bf16)
        rates[(name, "eager")], rates[(name, "optimized")] = eager_rate, fast_rate
        lat_batches = (1,) if quick and name == "paper" else (1, 32)
        eager_lat = {b: torch_latency_ms(model, size, b, repeats) for b in lat_batches}
        skip = quick and name in QUICK_SKIP_ONNX
        fast_lat = {} if skip else ort_latency_ms(model, size, lat_batches, repeats)
        fmt = lambda d, b: f"{d[b]:.1f}" if b in d else "-"  # noqa: E731
        table.add_row(name, str(size), "eager", str(batch), f"{eager_rate:.1f}", "1.00", fmt(eager_lat, 1), fmt(eager_lat, 32), "1.00")
        speed_b32 = f"{eager_lat[32] / fast_lat[32]:.2f}" if 32 in fast_lat else "-"
        table.add_row("", "", "fast", str(batch), f"{fast_rate:.1f}", f"{fast_rate / eager_rate:.2f}", fmt(fast_lat, 1), fmt(fast_lat, 32), speed_b32)
        del model
    console.print(table)
    console.print(f"1-min load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after (this benchmark's own "
                  f"threads count ~{torch.get_num_threads()}; more means other processes shared the cores)")  # fmt: skip
    for path in ("eager", "optimized"):
        ratio = rates[("afford-net", path)] / rates[("paper", path)]
        console.print(f"afford-net trains {ratio:.0f}x faster than paper ({path}); target >= 10x: {'met' if ratio >= 10 else 'NOT met'}")
    gain = rates[("afford-net", "optimized")] / rates[("afford-net", "eager")]
    console.print(f"afford-net optimized/eager training: {gain:.2f}x; target >= 1.3x: {'met' if gain >= 1.3 else 'NOT met'}")
