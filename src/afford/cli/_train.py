"""``afford train`` and ``afford models``."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add ``train`` and ``models`` to ``app``."""

    @app.command("train")
    def train_cmd(
        dataset: Path = typer.Argument(..., help="Dataset folder (views.parquet with a split column, images/)."),
        out: Path = typer.Option(..., "--out", "-o", help="Run folder to write (config.json, best.pt, last.pt, metrics.csv, tb/)."),
        model: str = typer.Option("afford-net", "--model", "-m", help="Model name; `afford models` lists them."),
        tasks: str = typer.Option("all", "--tasks", help="'all' or comma-separated task names."),
        epochs: int = typer.Option(50, "--epochs", help="Epochs (paper: 50)."),
        batch_size: int = typer.Option(32, "--batch-size", help="Global batch size (paper: 32)."),
        lr: float = typer.Option(1e-4, "--lr", help="RMSprop learning rate (paper: 1e-4)."),
        input_size: int | None = typer.Option(None, "--input-size", help="Square input side in pixels (default: the model's own)."),
        augment: str = typer.Option("label-safe", "--augment", help="label-safe | paper | none."),
        loss: str = typer.Option("default", "--loss", help="default (wrap-aware heading, 3-way lanes...) | paper (one output per task, MSE/BCE)."),
        single_task: bool = typer.Option(False, "--single-task", help="One model per task (the paper's setup), in RUN/<task>/."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last.pt."),
        label_smoothing: float = typer.Option(0.0, "--label-smoothing", help="eps for the binary and lanes losses while training (0: none)."),
        precise_bn: int = typer.Option(0, "--precise-bn", help="Recompute BatchNorm statistics from this many training batches before each validation (0: off)."),
        seed: int = typer.Option(0, "--seed", help="Seed of initialisation, shuffling and augmentation."),
        init_from: Path | None = typer.Option(None, "--init-from", help="Start from this run's (or checkpoint's) weights: fine-tuning."),
        deterministic: bool = typer.Option(False, "--deterministic", help="Deterministic algorithms only (slower on GPU)."),
        device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
        compile: bool = typer.Option(False, "--compile", help="torch.compile the model."),
        precision: str = typer.Option("auto", "--precision", help="auto (bf16 autocast on CUDA / CPUs with native bf16) | fp32 | bf16."),
        max_minutes: float | None = typer.Option(None, "--max-minutes", help="Stop after this many minutes (still writes best/last/metrics); --single-task shares it among the tasks."),
        workers: int = typer.Option(0, "--workers", help="DataLoader worker processes (0: main process)."),
        checkpoint_minutes: float = typer.Option(10.0, "--checkpoint-minutes", help="Mid-epoch checkpoint interval, minutes (0: off)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
    ) -> None:
        """Train a model on a dataset; Ctrl-C or --max-minutes stop cleanly, --resume continues exactly.

        Optimizer and defaults are the paper's: RMSprop (Keras rho 0.9, eps 1e-7), lr 1e-4, batch 32,
        50 epochs, L2 1e-4 on conv/dense kernels. Runs under torchrun for several GPUs or processes.
        """
        from rich.console import Console

        from afford.train import TrainConfig, train

        console = Console(stderr=True)
        config = TrainConfig(
            model=model, tasks=tasks, input_size=input_size, loss=loss, augment=augment, single_task=single_task,
            epochs=epochs, batch_size=batch_size, lr=lr, label_smoothing=label_smoothing, precise_bn=precise_bn, seed=seed, deterministic=deterministic, device=device,
            compile=compile, precision=precision, max_minutes=max_minutes, workers=workers, checkpoint_minutes=checkpoint_minutes,
            init_from=str(init_from) if init_from is not None else "",
        )  # fmt: skip
        if resume and not (out / "config.json").is_file():  # a kill before the run began, or a mistyped --out
            console.print(f"--resume: {out} holds no run yet; starting a fresh one")
        result = train(dataset, config, out, resume=resume, console=console, progress=not quiet)
        state = "stopped by the time limit" if result.stopped_early else "finished"
        console.print(f"{state}: {result.epochs_done} epochs, {result.step} steps, best val loss {result.best_val:.4f} -> {out}")

    @app.command("models")
    def models_cmd(
        input_size: int | None = typer.Option(None, "--input-size", help="Measure at this input size instead of each model's own."),
    ) -> None:
        """List the registered models: trainable parameters and forward GFLOPs per image at the input size."""
        from rich.console import Console
        from rich.table import Table

        from afford._errors import InputError
        from afford.label.affordances import TASK_NAMES
        from afford.models import list_models, model_entry, model_stats

        if input_size is not None and input_size < 1:
            raise InputError(f"--input-size must be a positive number of pixels, not {input_size}")
        table = Table(title="afford models (GFLOPs = 2 x multiply-accumulates, one image, forward)")
        for col in ("model", "input", "params (7 tasks)", "params (1 output)", "GFLOPs", "note"):
            table.add_column(col, justify="left" if col in ("model", "note") else "right")
        for name in list_models():
            if input_size is not None and input_size < model_entry(name).min_input_size:
                table.add_row(name, f"{input_size}", "-", "-", "-",
                              f"needs at least {model_entry(name).min_input_size} px")
                continue
            multi = model_stats(name, tasks=TASK_NAMES, input_size=input_size)
            single = model_stats(name, tasks=("wrong_way",), input_size=input_size, loss="paper")
            table.add_row(name, f"{multi.input_size}", f"{multi.parameters:,}", f"{single.parameters:,}", f"{multi.gflops:.3f}", multi.note)
        Console().print(table)
