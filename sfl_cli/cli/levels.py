"""sfl sample-levels, info and render: level sets."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from sfl_cli.cli.common import (
    ENV_HELP,
    SET_HELP,
    app,
    parse_sets,
    print_json,
    print_run,
    print_summary,
    progress_bar,
    stderr,
    stdout,
)
from sfl_cli.errors import SflError


@app.command("sample-levels")
def sample_levels(
    env: str = typer.Option(..., "--env", help=ENV_HELP),
    n: int = typer.Option(..., "-n", "--num-levels", help="Number of levels to write."),
    output: Path = typer.Option(..., "-o", "--output", help="Output Parquet file (an existing one is kept unless "
                                "--force)."),
    seed: int = typer.Option(0, "--seed", help="Random seed: same arguments, same levels."),
    solvable_only: bool = typer.Option(False, "--solvable-only", help="Redraw each unsolvable level (jaxnav-multi: "
                                       "unsolvable for any robot) inside one compiled loop, up to 1000 draws per "
                                       "level (a level with no solvable draw among them is an error); the summary "
                                       "gives the acceptance rate. xland rulesets all count as solvable."),
    sets: List[str] = typer.Option([], "--set", help=SET_HELP),
    from_benchmark: Optional[Path] = typer.Option(None, "--from-benchmark", help="xland only: take the rulesets "
                                                  "from an xminigrid benchmark file on disk (e.g. "
                                                  "~/.xland_minigrid/high_3m_v3), N of them chosen by --seed "
                                                  "without replacement; nothing is downloaded."),
    unsolvable_draws: Optional[int] = typer.Option(None, "--unsolvable-draws", metavar="D",
                                         help="With --solvable-only: measure the unsolvable fraction of the env's "
                                         "training sampler on its first D plain draws of --seed (the first D levels "
                                         "of the same set without --solvable-only; jaxnav's --solvable-only draws "
                                         "goals in the start's free component instead) and store it in the set's "
                                         "generator metadata (default 2000; 0: do not measure). Without --solvable-only the set "
                                         "itself is the draws."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout: {path, env, "
                                 "env_params, generator, levels, columns, metrics: {column: {count, mean, min, max}}, "
                                 "...}, with acceptance_rate for a sampled set and unsolvable_fraction, "
                                 "unsolvable_draws: the fraction of draws of the training sampler that the env's "
                                 "solvability check rejects, and how many draws it was measured on."),
):
    """Sample a level set and store it as Parquet (one row per level)."""
    from sfl_cli import atomic, envs, generate

    overrides = parse_sets(sets)
    environment = envs.make(env, **overrides)  # validate everything before any work
    if n <= 0:
        raise SflError(f"-n must be positive, got {n}")
    if from_benchmark is not None and env != "xland":
        raise SflError(f"--from-benchmark reads xminigrid benchmark files; use it with --env xland, not {env}")
    atomic.check_writable(output, force)
    with progress_bar() as progress:
        task = progress.add_task(f"sampling {env} levels", total=n)
        on_chunk = lambda done: progress.update(task, completed=done)
        if from_benchmark is not None:
            summary = generate.write_benchmark_level_set(from_benchmark, output, n, seed, environment.default_params,
                                                         force=force, on_chunk=on_chunk)
        else:
            summary = generate.write_level_set(output, env, n, seed, solvable_only, overrides, force=force,
                                               on_chunk=on_chunk,
                                               unsolvable_draws=generate.UNSOLVABLE_DRAWS if unsolvable_draws is None
                                               else unsolvable_draws)
    print_json(summary) if as_json else print_summary(summary, f"wrote {summary['levels']:,} levels")


@app.command()
def info(
    path: Path = typer.Argument(..., help="A level-set Parquet file or a run directory."),
    level: Optional[str] = typer.Option(None, "--level", help="Also show these rows (comma-separated indices) in "
                                        "words: xland's goal, rules and objects."),
    as_json: bool = typer.Option(False, "--json", help="Print the same summary as JSON on stdout (a level "
                                 "set: path, env, env_params, generator, levels, metrics; a run: its env, method, "
                                 "preset, seeds, status, trained_by (the process training it now, or null) and "
                                 "last update)."),
):
    """Show what a level set holds (env, params, generator, count, metrics) or summarise a run (with the
    versions of sfl, jax, jaxlib, flax, optax, numpy and pyarrow and the device it trained on; a warning
    on stderr when the installed versions differ, and one when a process is training the run now)."""
    if path.is_dir():
        from sfl_cli import runs

        summary = runs.summarize(path)
        for warning in (summary["training_warning"], summary["version_warning"]):
            if warning:
                stderr.print(warning, highlight=False, markup=False, soft_wrap=True)
        print_json(summary) if as_json else print_run(summary)
        return
    from sfl_cli import levelsets

    summary = levelsets.summarize(path)
    if level is not None:
        indices = parse_indices(level, "--level")
        summary["level_texts"] = [{"index": i, "text": text} for i, text in zip(indices, level_texts(path, indices))]
    if as_json:
        print_json(summary)
        return
    print_summary(summary, str(path))
    for entry in summary.get("level_texts", []):
        stdout.print(f"level {entry['index']}:\n{entry['text']}", highlight=False, markup=False)


def parse_indices(text: str, option: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise SflError(f"{option} expects comma-separated integers, got {text!r}")


def check_level_texts(path: Path):
    """The env of level set `path`, if its levels have a text form (`env.level_text`); SflError otherwise."""
    from sfl_cli import envs, levelsets

    env = envs.make(levelsets.read_metadata(path)[0]["env"])
    if not hasattr(env, "level_text"):
        raise SflError(f"{env.name} levels have no text form here (xland rulesets do)")
    return env


def level_texts(path: Path, indices: list[int]) -> list[str]:
    """Rows `indices` of level set `path` in words."""
    import operator

    import jax

    from sfl_cli import levelsets

    env = check_level_texts(path)
    level_set = levelsets.read(path)
    bad = [i for i in indices if not 0 <= i < len(level_set)]
    if bad:
        raise SflError(f"index {bad[0]} is out of range: {path} holds {len(level_set)} levels")
    return [env.level_text(jax.tree.map(operator.itemgetter(i), level_set.levels), level_set.params) for i in indices]


@app.command()
def render(
    path: Path = typer.Argument(..., help="A level-set Parquet file."),
    output: Path = typer.Option(..., "-o", "--output", help="Output image (PNG, or any matplotlib format)."),
    index: Optional[str] = typer.Option(None, "--index", help="Comma-separated row indices, e.g. 0,5,9."),
    first: Optional[int] = typer.Option(None, "--first", help="Render the first N levels (default 16 when "
                                        "--index is not given)."),
    columns: Optional[int] = typer.Option(None, "--columns", help="Images per row of the grid (default 4, or 8 for more "
                                          "than 8 levels; never more than the levels rendered)."),
    text: Optional[Path] = typer.Option(None, "--text", help="Also write the rendered levels in words to this text "
                                        "file (xland: goal, rules and objects of each ruleset)."),
):
    """Render levels of a level set as a captioned grid (name or level_id, solvable, shortest path); xland
    images show one initial grid (the layout and object places are drawn anew at each reset)."""
    from sfl_cli import atomic, plotting

    if index is not None and first is not None:
        raise SflError("give either --index or --first, not both")
    indices = None if index is None else parse_indices(index, "--index")
    if first is not None and first <= 0:
        raise SflError(f"--first must be positive, got {first}")
    if text is not None:
        check_level_texts(path)
        atomic.check_writable(text)
    result = plotting.render_level_set(path, output, indices=indices, first=first, columns=columns)
    if text is not None:
        blocks = [f"level {i}:\n{words}" for i, words in zip(result["levels"], level_texts(path, result["levels"]))]
        atomic.write_bytes(text, ("\n\n".join(blocks) + "\n").encode())
    stderr.print(f"wrote {result['output']}{f' and {text}' if text else ''} ({len(result['levels'])} levels)")
