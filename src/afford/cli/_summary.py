"""Rich tables shared by commands that print label summaries."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.table import Table


def print_label_summary(summary: dict[str, Any], *, title: str, console: Console | None = None) -> None:
    """Print views per status, labelled count and classes per affordance, and reasons."""
    console = console or Console()
    console.print(f"[bold]{title}[/bold]", soft_wrap=True)
    status = Table(show_header=True)
    status.add_column("status")
    status.add_column("views", justify="right")
    for name, count in summary["status"].items():
        status.add_row(str(name), f"{count:,}")
    console.print(status)
    per = Table(show_header=True)
    per.add_column("affordance")
    per.add_column("labelled", justify="right")
    per.add_column("classes / mean")
    for name, entry in summary["affordances"].items():
        detail = (
            ", ".join(f"{k}: {v:,}" for k, v in entry["classes"].items())
            if "classes" in entry
            else ("" if entry.get("mean") is None else f"mean {entry['mean']:.2f}")
        )
        per.add_row(name, f"{entry['labelled']:,}", detail)
    console.print(per)
    if summary["reasons"]:
        why = Table(show_header=True)
        why.add_column("reason (label unknown; match:* = warning)")
        why.add_column("views", justify="right")
        for code, count in summary["reasons"].items():
            why.add_row(code, f"{count:,}")
        console.print(why)
