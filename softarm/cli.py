"""The ``softarm`` command line (click)."""

from __future__ import annotations

import json
import sys

import click

from ._version import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="softarm")
def main() -> None:
    """softarm: dynamic control of pneumatic soft robotic arms."""


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object only.")
@click.option("--quick", is_flag=True, help="Fewer repeats (for smoke tests).")
@click.option("--only", multiple=True, help="Run only these benchmark groups.")
def bench(as_json: bool, quick: bool, only: tuple[str, ...]) -> None:
    """Speed figures: medians, in µs per call or simulated seconds per wall second."""
    from . import bench as b

    unknown = set(only) - set(b.BENCHMARKS)
    if unknown:
        raise click.BadParameter(f"unknown benchmark(s) {sorted(unknown)}; "
                                 f"known: {sorted(b.BENCHMARKS)}", param_hint="--only")
    if as_json:
        figures = b.run(only or None, quick=quick)
        click.echo(json.dumps(figures))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    figures = b.run(only or None, quick=quick,
                    progress=lambda name: console.print(f"[dim]running {name} …[/dim]"))
    table = Table(title=f"softarm {__version__} benchmarks")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit / meaning")
    for key, value in figures.items():
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        table.add_row(key, text, b.UNITS.get(key, ""))
    console.print(table)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
