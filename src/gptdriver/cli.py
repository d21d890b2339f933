"""The ``gptdriver`` command line. Thin on purpose: parse arguments, call the library, print.

Errors the user can fix (:class:`~gptdriver.errors.GptDriverError`) print as one line and exit 1;
usage errors exit 2, as click does.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import typer
from rich.console import Console

from gptdriver.errors import GptDriverError

app = typer.Typer(
    name="gptdriver",
    help="GPT-Driver: plan driving trajectories with a language model. "
    "Data flows sources -> frames -> language -> planners -> evaluation -> reports.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
import_app = typer.Typer(help="Import recorded driving data into a gptdriver dataset.", no_args_is_help=True)
app.add_typer(import_app, name="import")
experiment_app = typer.Typer(help="The paper's experiments: few-shot study, in-context learning.", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")
console = Console()
err_console = Console(stderr=True)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (also the console script's entry point)."""
    try:
        app(args=argv, prog_name="gptdriver", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Abort:
        err_console.print("aborted")
        return 130
    except GptDriverError as exc:
        err_console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    return 0


def entry_point() -> None:
    sys.exit(main())


# ---------------------------------------------------------------------------------------------
# Data: sources -> frames -> dataset
# ---------------------------------------------------------------------------------------------


@app.command()
def info(
    data: Path = typer.Argument(..., help="A dataset directory (made by simulate or import)."),
    as_json: bool = typer.Option(False, "--json", help="Print the counts as JSON instead of tables."),
) -> None:
    """Counts of a dataset: frames, scenes, splits, commands, categories, meta actions, neighbours."""
    from gptdriver.dataset.info import dataset_info, render_info

    summary = dataset_info(data)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        render_info(summary, console)
