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

What the fast path gains depends on the CPU. With native bf16 (AVX512-BF16 or AMX) it trains in
bf16 autocast: on a 2-core Intel Xeon VM with AMX (this stop's machine) afford-net trained 183 -> 362
images/s (1.97x; an earlier machine with AVX512-BF16: 218 -> 464, 2.13x). ``seff-alexnet`` gains
little there (1.03x): its step is mostly RMSprop over 57 M parameters, bf16 casts and LRN, not
convolution. Without native bf16 the arithmetic stays fp32 and only the layout changes: on an AMD
EPYC VM (Zen 1: AVX2 with 128-bit FMA units) channels_last gave 1.11-1.27x, and the printed GFLOP/s
showed why little was left to gain: the two cores' fp32 peak is ~64 GFLOP/s (16 FLOP per cycle per
core at the 2.0 GHz the VM reports) and eager training, run alone, already reached ~38 of it; bf16
autocast there would be emulated, so the fast path leaves it off. Nor does splitting the cores help
(``bench/study_cpu_parallel.py``, on the AMD VM): two gloo DDP processes with one thread and batch 16
each trained 103.1 (NCHW) / 117.8 (channels_last) images/s against 107.9 / 129.5 for one process
with two threads; a profile of the channels_last step is 55 % convolution backward, 23 % forward,
9 % BatchNorm, 3 % optimizer.
With a GPU present the same table is measured on CUDA too (eager fp32 NCHW, bf16 + channels_last as
``afford train`` runs there, and that with ``torch.compile``): ``bench/gpu_session.sh`` runs it.

``torch.compile`` is not in the CPU fast path: measured on this 2-core CPU (afford-net, batch 32),
compiled training ran 64 (fp32) / 108 (bf16) images/s against 437 for eager channels_last + bf16,
after a 52 s first step; ``--compile`` stays available for CUDA (and is measured in the CUDA table).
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
from afford.models import create_model, forward_gflops, list_models, model_entry
from afford.train.loop import _cpu_fast_path  # the exact settings afford train uses on this CPU

# (train batch, train steps, latency repeats) per model, full / quick
PLAN = {
    "afford-net": {"full": (32, 8, 20), "quick": (32, 3, 5)},
    "seff-alexnet": {"full": (16, 4, 5), "quick": (8, 1, 2)},
    "paper": {"full": (8, 3, 3), "quick": (2, 1, 1)},
}
# alternating eager / fast rounds: afford-net (the speed-up target) gets the most; one round of the big
# two was noise-dominated (seff-alexnet read 0.91x in one `ONLY=train` run, 1.03x as the median of three
# rounds in a full `make bench`)
ROUNDS = {"full": {"afford-net": 5, "seff-alexnet": 3, "paper": 3}, "quick": {}}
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


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def train_rate(name: str, size: int, batch: int, steps: int, *, channels_last: bool, bf16: bool,
               device: str = "cpu", compile_model: bool = False) -> float:  # fmt: skip
    """Training images per second (median step time over ``steps`` after the warm-up steps)."""
    torch.manual_seed(0)
    model = create_model(name, input_size=size).train()
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = model.to(device, memory_format=fmt)
    forward = torch.compile(model) if compile_model else model
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4, alpha=0.9, eps=1e-7)
    x = torch.rand(batch, 3, size, size, device=device).contiguous(memory_format=fmt)
    y, k = _targets(batch)
    y, k = ({t: v.to(device) for t, v in d.items()} for d in (y, k))
    warmup = 3 if compile_model or device == "cuda" else 1  # compilation / cuDNN autotuning
    times = []
    for _ in range(steps + warmup):
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast(device, dtype=torch.bfloat16, enabled=bf16):
            out = forward(x)
        loss = sum(model.loss(out, y, k).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return batch / float(np.median(times[warmup:]))


def torch_latency_ms(model: torch.nn.Module, size: int, batch: int, repeats: int, *, device: str = "cpu",
                     channels_last: bool = False, bf16: bool = False) -> float:  # fmt: skip
    """Median wall time (ms) of one forward pass of ``batch`` images."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    x = torch.rand(batch, 3, size, size, device=device).contiguous(memory_format=fmt)
    with torch.no_grad(), torch.autocast(device, dtype=torch.bfloat16, enabled=bf16):
        for _ in range(3 if device == "cuda" else 1):
            model(x)
        times = []
        for _ in range(repeats):
            _sync(device)
            t0 = time.perf_counter()
            model(x)
            _sync(device)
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


def _table(title: str, caption: str) -> Table:
    """The results table, CPU or CUDA: one row per model and path."""
    table = Table(title=title, caption=caption)
    for col in ("model", "px", "path", "batch", "train img/s", "x", "b1 ms", "b32 ms", "x b32"):
        table.add_column(col, justify="left" if col in ("model", "path") else "right", no_wrap=col == "model")
    return table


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
    table = _table(f"train / infer on this CPU ({os.cpu_count()} cores, {torch.get_num_threads()} threads)",
                   f"eager = fp32 NCHW PyTorch; fast = {fast}; x = speed-up over eager")
    load_before = os.getloadavg()[0]
    rates: dict[tuple[str, str], float] = {}
    for name in list_models():
        if name not in PLAN:
            continue
        batch, steps, repeats = PLAN[name][plan_key]
        model = create_model(name).eval()
        size = model.input_size
        # Eager and fast alternate, ``rounds`` times each, and each keeps its median rate: a shared
        # machine's load drifts over a minute, and measuring one path after the other would charge
        # that drift to one of them.
        rounds = ROUNDS[plan_key].get(name, 1)
        eager_runs, fast_runs = [], []
        for _ in range(rounds):
            eager_runs.append(train_rate(name, size, batch, steps, channels_last=False, bf16=False))
            fast_runs.append(train_rate(name, size, batch, steps, channels_last=cl, bf16=bf16))
        eager_rate, fast_rate = float(np.median(eager_runs)), float(np.median(fast_runs))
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
        console.print(f"afford-net (batch {PLAN['afford-net'][plan_key][0]}) trains {ratio:.0f}x faster than paper (batch "
                      f"{PLAN['paper'][plan_key][0]}, {path}); target >= 10x: {'met' if ratio >= 10 else 'NOT met'}")  # fmt: skip
    if not quick:
        _paper_at_equal_batch(console, rates, cl, bf16)
    gain = rates[("afford-net", "optimized")] / rates[("afford-net", "eager")]
    # What the arithmetic reaches: a training step is ~3 forward passes (forward, grad of input, grad of
    # weights), so a gain that stalls near the CPU's fp32 peak cannot come from layout alone.
    gf = 3 * forward_gflops(create_model("afford-net"))
    console.print(f"afford-net training arithmetic: {gf * rates[('afford-net', 'eager')]:.0f} GFLOP/s eager, "
                  f"{gf * rates[('afford-net', 'optimized')]:.0f} fast (3 x {gf / 3:.3f} GFLOP per image)")  # fmt: skip
    console.print(f"afford-net optimized/eager training: {gain:.2f}x; target >= 1.3x: {'met' if gain >= 1.3 else 'NOT met'} "
                  f"(CPU: {torch.backends.cpu.get_cpu_capability()}, native bf16 {'yes' if bf16 else 'no'}; "
                  f"{'channels_last + bf16 autocast' if bf16 else 'channels_last only: fp32 arithmetic either way'})")  # fmt: skip
    if torch.cuda.is_available():
        _run_cuda(console, plan_key)


# The table's paper rows train at batch 8 (a step at 32 takes ~20 s on 2 cores); this check, once per path, puts
# paper at afford-net's batch so the 10x verdict does not rest on batch sizes that differ.
PAPER_EQUAL_BATCH_STEPS = 1


def _paper_at_equal_batch(console, rates: dict[tuple[str, str], float], cl: bool, bf16: bool) -> None:
    """Train ``paper`` at afford-net's batch (the paper's 32) and print afford-net's speed-up at equal batch."""
    batch = PLAN["afford-net"]["full"][0]
    size = model_entry("paper").input_size  # (not a 214 M-parameter model built for one number)
    for path, (use_cl, use_bf16) in (("eager", (False, False)), ("optimized", (cl, bf16))):
        rate = train_rate("paper", size, batch, PAPER_EQUAL_BATCH_STEPS, channels_last=use_cl, bf16=use_bf16)
        ratio = rates[("afford-net", path)] / rate
        console.print(f"at equal batch {batch}: paper trains {rate:.2f} img/s ({path}, {PAPER_EQUAL_BATCH_STEPS} step after "
                      f"1 warm-up); afford-net is {ratio:.0f}x faster; target >= 10x: {'met' if ratio >= 10 else 'NOT met'}")  # fmt: skip


# (train batch, train steps, latency repeats) on CUDA: the paper's batch 32 for every model
CUDA_PLAN = {"full": (32, 30, 50), "quick": (32, 5, 10)}


def _run_cuda(console, plan_key: str, device: str = "cuda") -> None:
    """The same measurements on the GPU: eager fp32 NCHW against ``afford train``'s CUDA path (bf16
    autocast + channels_last, cuDNN autotuning), and that path with ``torch.compile``."""
    torch.backends.cudnn.benchmark = True
    batch, steps, repeats = CUDA_PLAN[plan_key]
    table = _table(f"train / infer on {torch.cuda.get_device_name() if device == 'cuda' else device}",
                   "eager = fp32 NCHW; fast = bf16 autocast + channels_last (afford train on CUDA); "
                   "compiled = fast + torch.compile (afford-net only); x = speed-up over eager")
    rates: dict[tuple[str, str], float] = {}
    for name in list_models():
        if name not in PLAN:
            continue
        size = create_model(name).input_size
        paths = {"eager": dict(channels_last=False, bf16=False), "fast": dict(channels_last=True, bf16=True)}
        if name == "afford-net":  # compiling the big two costs minutes of a 15-minute GPU lease
            paths["compiled"] = dict(channels_last=True, bf16=True, compile_model=True)
        eager_lat: dict[int, float] = {}
        for path, kw in paths.items():
            rates[(name, path)] = rate = train_rate(name, size, batch, steps, device=device, **kw)
            model = create_model(name).eval().to(device, memory_format=torch.channels_last if kw["channels_last"] else torch.contiguous_format)
            if kw.get("compile_model"):
                model = torch.compile(model)
            lat = {b: torch_latency_ms(model, size, b, repeats, device=device, channels_last=kw["channels_last"], bf16=kw["bf16"]) for b in (1, 32)}
            eager_lat = eager_lat or lat
            table.add_row(name if path == "eager" else "", str(size) if path == "eager" else "", path, str(batch), f"{rate:.0f}",
                          f"{rate / rates[(name, 'eager')]:.2f}", f"{lat[1]:.2f}", f"{lat[32]:.2f}", f"{eager_lat[32] / lat[32]:.2f}")  # fmt: skip
            del model
            if device == "cuda":
                torch.cuda.empty_cache()
    console.print(table)
    for path in ("eager", "fast"):
        if ("paper", path) in rates:
            ratio = rates[("afford-net", path)] / rates[("paper", path)]
            console.print(f"CUDA: afford-net trains {ratio:.0f}x faster than paper ({path})")
    gain = rates[("afford-net", "fast")] / rates[("afford-net", "eager")]
    console.print(f"CUDA: afford-net fast/eager training: {gain:.2f}x; target >= 1.3x: {'met' if gain >= 1.3 else 'NOT met'}")
