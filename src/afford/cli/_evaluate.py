"""``afford evaluate``, ``afford predict``, ``afford export``, ``afford compare-runs`` and ``afford pool-folds``."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to ``app``."""

    @app.command()
    def evaluate(
        run: Path = typer.Argument(..., help="Training run folder (afford train --out RUN)."),
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder with a split column."),
        out: Path = typer.Option(..., "--out", help="Report folder to write (metrics.json, report.md, figures/)."),
        split: str = typer.Option("test", "--split", help="Split to evaluate: train, val or test."),
        which: str = typer.Option("best", "--which", help="Checkpoint: best or last."),
        resamples: int = typer.Option(2000, "--resamples", help="Bootstrap resamples (>= 1000)."),
        seed: int = typer.Option(0, "--seed", help="Bootstrap seed (same seed, same CIs)."),
        confidence: float = typer.Option(0.95, "--confidence", help="Two-sided level of the percentile CIs."),
        cluster: str = typer.Option("auto", "--cluster", help="Resample panoramas (pano), views (none), or pano when pano_id exists (auto)."),
        threshold: str = typer.Option("0.5", "--threshold", help="Probability at or above which a binary affordance is 1, or 'val': per task, the one maximising balanced accuracy on the val split."),
        human: Path | None = typer.Option(None, "--human", help="CSV of human answers: view_id + task columns in label units."),
        baseline_dataset: Path | None = typer.Option(None, "--baseline-dataset", help="Dataset whose train split fits the baselines (default: --dataset)."),
        batch_size: int = typer.Option(64, "--batch-size", help="Inference batch size."),
        examples: int = typer.Option(6, "--examples", help="Best and worst example images per task."),
        figures: bool = typer.Option(True, "--figures/--no-figures", help="Draw the PNG figures."),
    ) -> None:
        """Evaluate RUN on one split: every metric beside its trivial baseline with bootstrap CIs, figures, report.md."""
        from rich.console import Console

        from afford.evaluate import EvaluateConfig, command_line
        from afford.evaluate import evaluate as run_evaluate

        config = EvaluateConfig(split=split, which=which, n_resamples=resamples, seed=seed, confidence=confidence,
                                cluster=cluster, threshold=_parse_threshold(threshold), batch_size=batch_size, n_examples=examples,
                                figures=figures)  # type: ignore[arg-type]
        command = command_line(run, dataset, out, config, human=human, baseline_dataset=baseline_dataset)
        metrics = run_evaluate(run, dataset, out=out, config=config, human=human,
                               baseline_dataset=baseline_dataset, command=command)
        console = Console(stderr=True)
        _print_verdicts(console, metrics["tasks"])
        from afford.evaluate.overlap import overlap_warnings

        for warning in overlap_warnings(metrics.get("training_overlap", [])):
            console.print(f"[yellow]warning: {warning}[/yellow]", soft_wrap=True)
        console.print(f"report: {out / 'report.md'}")

    @app.command()
    def predict(
        run: Path = typer.Argument(..., help="Training run folder."),
        images: list[Path] = typer.Argument(..., help="Image files (any size; resized to the model input)."),
        which: str = typer.Option("best", "--which", help="Checkpoint: best or last."),
        batch_size: int = typer.Option(64, "--batch-size", help="Inference batch size."),
    ) -> None:
        """Print one JSON object per image, in order: its path and every task's prediction in label units.

        Keys: path, the run's tasks (heading_angle degrees in (-180, 180], distance_to_intersection metres,
        num_lanes 1..3, binary tasks P(class 1)) and num_lanes_proba [P(1), P(2), P(3+)] with num_lanes.
        """
        import json

        from afford._errors import InputError
        from afford.evaluate.predict import check_images, iter_predictions
        from afford.train import check_run_dir, load_run

        check_run_dir(run)
        if batch_size < 1:
            raise InputError(f"--batch-size must be >= 1, got {batch_size}")
        check_images(images)  # fail on a bad image before loading the model
        loaded = load_run(run, which=which)
        for row in iter_predictions(loaded, images, batch_size=batch_size):  # bounded memory, rows as they come
            typer.echo(json.dumps(row, allow_nan=False))

    @app.command()
    def export(
        run: Path = typer.Argument(..., help="Training run folder."),
        onnx: Path = typer.Option(..., "--onnx", help="ONNX file to write."),
        which: str = typer.Option("best", "--which", help="Checkpoint: best or last."),
        opset: int = typer.Option(17, "--opset", help="ONNX opset (>= 17)."),
        tolerance: float = typer.Option(1e-3, "--tolerance", help="Max abs difference onnxruntime vs PyTorch, label units."),
    ) -> None:
        """Export RUN to ONNX (dynamic batch, outputs in label units) and check it against PyTorch with onnxruntime."""
        from rich.console import Console

        from afford.evaluate.export import check_export_args, export_onnx
        from afford.train import check_run_dir, load_run

        check_run_dir(run)
        check_export_args(onnx, opset=opset, tolerance=tolerance, run_dir=run)  # before the (slow) load and export
        check = export_onnx(load_run(run, which=which), onnx, opset=opset, tolerance=tolerance)
        Console(stderr=True).print(
            f"wrote {onnx}: input {check['input']}, outputs {', '.join(check['outputs'])}; onnxruntime vs PyTorch "
            f"max abs diff {check['max_abs_diff']:.3g} (tolerance {tolerance:g}) on {check['n_checked']} random images"
        )

    @app.command("compare-runs")
    def compare_runs_cmd(
        reports: list[Path] = typer.Argument(..., help="Report folders written by afford evaluate."),
    ) -> None:
        """Print a markdown table: one row per report, one column per affordance (primary metric, its CI)."""
        from afford.evaluate.report import compare_runs

        typer.echo(compare_runs(reports))

    @app.command("pool-folds")
    def pool_folds_cmd(
        reports: list[Path] = typer.Argument(..., help="Report folders of afford evaluate, one per cross-validation fold."),
        out: Path = typer.Option(..., "--out", help="Folder for the pooled metrics.json, report.md, predictions.parquet."),
        resamples: int = typer.Option(2000, "--resamples", help="Bootstrap resamples (>= 1000)."),
        seed: int = typer.Option(0, "--seed", help="Bootstrap seed."),
        confidence: float = typer.Option(0.95, "--confidence", help="Two-sided level of the percentile CIs."),
        cluster: str = typer.Option("auto", "--cluster", help="Resample panoramas (pano), views (none), or pano when pano_id exists (auto)."),
    ) -> None:
        """Score K folds' test sets as one (afford split --folds K): each view with its own fold's run, baseline and threshold."""
        import shlex

        from rich.console import Console

        from afford.evaluate.crossval import PoolConfig, pool_folds

        config = PoolConfig(n_resamples=resamples, seed=seed, confidence=confidence, cluster=cluster)
        command = shlex.join(["afford", "pool-folds", *map(str, reports), "--out", str(out), "--resamples", str(resamples),
                              "--seed", str(seed), "--confidence", repr(float(confidence)), "--cluster", cluster])
        pooled = pool_folds(reports, out=out, config=config, command=command)
        console = Console(stderr=True)
        _print_verdicts(console, pooled["tasks"])
        if not pooled["fold_check"]["checked"]:
            console.print(f"[yellow]note: {pooled['fold_check']['note']}[/yellow]", soft_wrap=True)
        elif pooled["fold_check"]["missing"]:
            console.print(f"[yellow]warning: folds {pooled['fold_check']['missing']} are missing[/yellow]")
        console.print(f"report: {out / 'report.md'}")


def _print_verdicts(console, tasks: dict) -> None:
    """One line per task: primary metric of model and baseline, and the verdict report.md gives."""
    from afford.evaluate.metrics import predictions_collapsed

    for task, res in tasks.items():
        if "skipped" in res:
            console.print(f"{task}: not evaluated ({res['skipped']})")
            continue
        if "unscoreable" in res:
            console.print(f"{task}: not scoreable ({res['unscoreable']}, n={res['n_evaluated']})")
            continue
        p = res["primary_metric"]
        m = res["metrics"][p]
        if m["difference"]["ci"] is None:  # as report.md: no interval, no verdict
            verdict = f"too few to judge: {res['no_interval']}" if "no_interval" in res else "undefined"
        else:
            verdict = "beats baseline" if m["beats_baseline"] else "does NOT beat baseline"
        if predictions_collapsed(res):
            verdict += "; predictions collapsed to one answer"
        base = m["baseline"]["value"]
        console.print(f"{task}: {p} model {m['model']['value']:.4g} vs baseline "
                      f"{'n/a' if base is None else format(base, '.4g')} ({verdict}, n={res['n_evaluated']})")


def _parse_threshold(text: str) -> float | str:
    from afford._errors import InputError

    if text.strip().lower() == "val":
        return "val"
    try:
        return float(text)
    except ValueError:
        raise InputError(f"--threshold must be a probability in (0, 1) or 'val', got {text!r}") from None
