"""The ``gptdriver`` command line. Thin on purpose: parse arguments, call the library, print.

One module per command group, in the order data flows: :mod:`.data` (info, simulate, kinematics,
merge), :mod:`.imports` (import commonroad, nuscenes, gptdriver-cache), :mod:`.language` (export,
prompt, tokens), :mod:`.planners` (baseline, plan), :mod:`.training` (train, finetune-openai),
:mod:`.evaluation` (evaluate, report, viz, demo), :mod:`.experiments` (experiment few-shot,
experiment icl, experiment proposal-blend) and :mod:`.serving` (serve, closed-loop).
:data:`COMMANDS` and the two groups' tables name them all, in the order ``--help`` lists them.

Errors the user can fix (:class:`~gptdriver.errors.GptDriverError`) print as one line and exit 1;
usage errors exit 2, as click does.
"""

from __future__ import annotations

import sys
import warnings

import typer
from rich.markup import escape

from gptdriver.cli import data, evaluation, experiments, imports, language, planners, serving, training
from gptdriver.cli.common import err_console, warn
from gptdriver.errors import GptDriverError, GptDriverWarning

try:  # typer >= 0.29 raises the usage errors of the click copy it bundles, not click's own.
    from typer._click.exceptions import ClickException
except ImportError:  # pragma: no cover - older typer uses click itself
    from click import ClickException

app = typer.Typer(
    name="gptdriver",
    help="GPT-Driver: plan driving trajectories with a language model. "
    "Data flows sources -> frames -> language -> planners -> evaluation -> reports.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
import_app = typer.Typer(help="Import recorded driving data into a gptdriver dataset.", no_args_is_help=True)
experiment_app = typer.Typer(
    help="The paper's experiments: few-shot study, in-context learning; fitting a run's proposal blend.",
    no_args_is_help=True,
)

# Every command and the module that holds it, in the order data flows (the order of --help).
COMMANDS = {
    "info": data.info,
    "simulate": data.simulate,
    "kinematics": data.kinematics,
    "merge": data.merge,
    "export": language.export,
    "prompt": language.prompt,
    "tokens": language.tokens,
    "baseline": planners.baseline,
    "train": training.train,
    "plan": planners.plan,
    "finetune-openai": training.finetune_openai,
    "evaluate": evaluation.evaluate,
    "report": evaluation.report,
    "viz": evaluation.viz,
    "demo": evaluation.demo,
    "serve": serving.serve,
    "closed-loop": serving.closed_loop,
}
IMPORT_COMMANDS = {
    "commonroad": imports.import_commonroad,
    "nuscenes": imports.import_nuscenes,
    "gptdriver-cache": imports.import_gptdriver_cache,
}
EXPERIMENT_COMMANDS = {
    "few-shot": experiments.few_shot,
    "icl": experiments.icl,
    "proposal-blend": experiments.proposal_blend,
}
for typer_app, commands in ((app, COMMANDS), (import_app, IMPORT_COMMANDS), (experiment_app, EXPERIMENT_COMMANDS)):
    for name, command in commands.items():
        typer_app.command(name)(command)
app.add_typer(import_app, name="import")
app.add_typer(experiment_app, name="experiment")


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (also the console script's entry point).

    gptdriver's own warnings (:class:`~gptdriver.errors.GptDriverWarning`) print as one
    ``warning:`` line each, every time; other libraries' warnings as Python shows them."""
    with warnings.catch_warnings():
        shown_by_python = warnings.showwarning

        def show(message, category, *where) -> None:
            if issubclass(category, GptDriverWarning):
                warn(str(message))
            else:
                shown_by_python(message, category, *where)

        warnings.simplefilter("always", GptDriverWarning)
        warnings.showwarning = show
        return _run(argv)


def _run(argv: list[str] | None) -> int:
    try:
        app(args=argv, prog_name="gptdriver", standalone_mode=False)
    except typer.Exit as exc:
        return exc.exit_code
    except ClickException as exc:
        exc.show()
        return exc.exit_code
    except typer.Abort:
        err_console.print("aborted")
        return 130
    except GptDriverError as exc:
        # escape: messages may hold brackets (e.g. gptdriver[nuscenes]) that rich would take for markup.
        err_console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    return 0


def entry_point() -> None:
    sys.exit(main())
