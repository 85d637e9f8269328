"""Would splitting the CPU cores between data-parallel processes train afford-net faster? And where does a step go?

    .venv/bin/python bench/study_cpu_parallel.py [--rounds 2] [--steps 6]

Compares, for afford-net at 128 px and 32 images per optimizer step, NCHW and channels_last:

* one process with one intra-op thread per core, batch 32 (``bench_train.train_rate``, as
  ``afford train`` runs on CPU);
* one gloo DDP process per core with one thread each, batch 32 / cores per process (what
  ``torchrun --nproc_per_node`` would give), gradients all-reduced every step.

The paths alternate ``--rounds`` times; each rate is the median step time after one warm-up step.
Then one channels_last step is profiled (``torch.profiler``) and its self CPU time grouped into
convolution forward / backward, BatchNorm, optimizer and the rest. The result is quoted in
bench_train's docstring. Not part of ``make bench`` (about two minutes; ``bench_train`` measures the
paths ``afford train`` takes).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from bench_train import _targets, train_rate

from afford.models import create_model

MODEL, SIZE, BATCH = "afford-net", 128, 32


def _ddp_worker(rank: int, world: int, port: int, channels_last: bool, steps: int, queue) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    model = create_model(MODEL, input_size=SIZE).train().to(memory_format=fmt)
    ddp = torch.nn.parallel.DistributedDataParallel(model)
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4, alpha=0.9, eps=1e-7)
    batch = BATCH // world
    x = torch.rand(batch, 3, SIZE, SIZE).contiguous(memory_format=fmt)
    y, k = _targets(batch)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        loss = sum(model.loss(ddp(x), y, k).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()  # DDP all-reduces the gradients here
        opt.step()
        times.append(time.perf_counter() - t0)
    if rank == 0:
        queue.put(BATCH / float(np.median(times[1:])))
    dist.destroy_process_group()


def ddp_rate(channels_last: bool, steps: int, world: int, port: int) -> float:
    """Training images/s (all processes together) of ``world`` one-thread gloo processes."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_ddp_worker, args=(r, world, port, channels_last, steps, queue)) for r in range(world)]
    for p in procs:
        p.start()
    rate = queue.get()
    for p in procs:
        p.join()
    return rate


def step_profile() -> dict[str, float]:
    """Share of one channels_last training step's self CPU time per kind of work."""
    from torch.profiler import profile

    torch.manual_seed(0)
    model = create_model(MODEL, input_size=SIZE).train().to(memory_format=torch.channels_last)
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-4, alpha=0.9, eps=1e-7)
    x = torch.rand(BATCH, 3, SIZE, SIZE).contiguous(memory_format=torch.channels_last)
    y, k = _targets(BATCH)

    def step():
        loss = sum(model.loss(model(x), y, k).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up
    with profile() as prof:
        step()
    groups = {"convolution backward": 0.0, "convolution forward": 0.0, "BatchNorm": 0.0, "optimizer": 0.0, "rest": 0.0}
    for ev in prof.key_averages():
        name = ev.key
        if name == "aten::convolution_backward":
            group = "convolution backward"
        elif name in ("aten::mkldnn_convolution", "aten::convolution", "aten::_convolution"):
            group = "convolution forward"
        elif "batch_norm" in name:
            group = "BatchNorm"
        elif name.startswith("Optimizer.") or name in ("aten::addcdiv_", "aten::addcmul_", "aten::sqrt"):
            group = "optimizer"
        else:
            group = "rest"
        groups[group] += ev.self_cpu_time_total
    total = sum(groups.values())
    return {g: v / total for g, v in groups.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    runs: dict[str, list[float]] = {}
    for r in range(args.rounds):
        for cl in (False, True):
            layout = "channels_last" if cl else "NCHW"
            torch.set_num_threads(cores)
            runs.setdefault(f"1 process x {cores} threads, {layout}", []).append(
                train_rate(MODEL, SIZE, BATCH, args.steps, channels_last=cl, bf16=False))
            runs.setdefault(f"{cores} processes x 1 thread, {layout}", []).append(
                ddp_rate(cl, args.steps, cores, 29600 + 2 * r + cl))
    print(f"{MODEL} {SIZE} px, {BATCH} images per step, {args.rounds} alternating rounds, median:")
    for name, rates in runs.items():
        print(f"  {name:36s} {np.median(rates):7.1f} img/s   rounds {[round(v, 1) for v in rates]}")
    torch.set_num_threads(cores)
    print("one channels_last step, self CPU time: "
          + ", ".join(f"{g} {share:.0%}" for g, share in step_profile().items()))  # fmt: skip


if __name__ == "__main__":
    main()
