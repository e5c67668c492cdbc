"""sfl envs and sfl methods: what is installed (built in, or a plug-in's entry point)."""

from __future__ import annotations

import typer
from rich.table import Table

from sfl_cli.cli.common import app, print_json, stdout


def _print_rows(title: str, rows: list[dict], columns: dict[str, str]) -> None:
    table = Table(title=title, header_style="bold")
    for header in columns.values():
        table.add_column(header)
    for row in rows:
        table.add_row(*(", ".join(map(str, value)) if isinstance(value, list) else str(value or "—")
                        for value in (row[key] for key in columns)))
    stdout.print(table)


@app.command()
def envs(as_json: bool = typer.Option(False, "--json", help="Print the list as JSON on stdout.")):
    """List the environments --env accepts: name, the package that provides it, its curricula and test sets."""
    from sfl_cli import catalogue

    rows = catalogue.describe_envs()
    if as_json:
        print_json(rows)
    else:
        _print_rows("environments", rows, {"name": "env", "package": "package", "curricula": "curricula (--method)",
                                           "test_sets": "test sets"})


@app.command()
def methods(as_json: bool = typer.Option(False, "--json", help="Print the list as JSON on stdout.")):
    """List the curricula --method accepts: name, the package that provides it, the config key --score sets,
    the scores it accepts and the envs it trains on."""
    from sfl_cli import catalogue

    rows = catalogue.describe_methods()
    if as_json:
        print_json(rows)
    else:
        _print_rows("curricula", rows, {"name": "method", "package": "package", "score_key": "--score sets",
                                        "scores": "scores", "envs": "envs"})
