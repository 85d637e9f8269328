"""``make bench``: every benchmark of the project, each printing a table.

Each ``bench/bench_*.py`` module has a ``run(console, quick: bool)`` function.
``--only NAME`` runs the modules whose name contains NAME.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

from rich.console import Console

HERE = Path(__file__).resolve().parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--only", default="", help="run only benchmarks whose name contains this")
    parser.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    args = parser.parse_args()
    console = Console()
    modules = sorted(p for p in HERE.glob("bench_*.py") if args.only in p.stem)
    if not modules:
        console.print(f"no benchmark matches {args.only!r}")
        return 2
    # A benchmark may pin itself to one core (label) or set library thread counts (crop): every module
    # starts from the cores this process started with, or a later one would be timed on one core.
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    for path in modules:
        if cores is not None:
            os.sched_setaffinity(0, cores)
        _reset_threads()
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[path.stem] = module
        spec.loader.exec_module(module)
        console.rule(f"[bold]{path.stem}")
        t0 = time.perf_counter()
        module.run(console, quick=args.quick)
        console.print(f"[dim]{path.stem} took {time.perf_counter() - t0:.1f} s[/dim]")
    return 0


def _reset_threads() -> None:
    """OpenCV and torch back to one thread per core (only the libraries already imported)."""
    n = os.cpu_count() or 1
    if "cv2" in sys.modules:
        sys.modules["cv2"].setNumThreads(n)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)


if __name__ == "__main__":
    sys.exit(main())
