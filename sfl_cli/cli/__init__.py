"""The `sfl` command line: parse, call the library, print (a table on stdout, or `--json`).

Progress bars and logs go to stderr. Bad input ends in one line on stderr and a non-zero exit code.
One module per group of commands; importing them registers their commands on the one app.
"""

from __future__ import annotations

import sys

import typer

from sfl_cli.cli import levels, training, sweeps, evaluation, exchange, analysis, reporting, catalogue  # noqa: F401, I001 (registering, in help order)
from sfl_cli.cli import common
from sfl_cli.cli.common import app, stderr
from sfl_cli.errors import SflError

__all__ = ["app", "main"]


def main(argv: list[str] | None = None) -> None:
    """Entry point: runs the app, turning errors into one line on stderr and an exit code.

    Usage errors are recognised by duck typing, since typer has both used and vendored click."""
    common.invocation[:] = sys.argv[1:] if argv is None else [str(arg) for arg in argv]
    command = typer.main.get_command(app)
    try:
        code = command.main(args=argv, prog_name="sfl", standalone_mode=False)
    except SflError as error:
        stderr.print(f"sfl: error: {error}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(getattr(error, "exit_code", 1))  # 1, or the error's own (a locked run: 75)
    except (typer.Abort, KeyboardInterrupt):
        stderr.print("sfl: interrupted; no partial output was left", highlight=False)
        sys.exit(130)
    except Exception as error:
        if not (hasattr(error, "format_message") and hasattr(error, "exit_code")):
            raise
        if type(error).__name__ == "NoArgsIsHelpError":  # bare `sfl`: the help text is the answer
            print(error.format_message())
            sys.exit(0)
        hint = f" (see 'sfl {error.ctx.info_name} --help')" if getattr(error, "ctx", None) is not None else ""
        stderr.print(f"sfl: error: {error.format_message()}{hint}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(error.exit_code)
    sys.exit(code if isinstance(code, int) else 0)
