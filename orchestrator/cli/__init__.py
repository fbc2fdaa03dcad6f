"""The ``amorph`` command line, one module per command group: ``consensus``, ``run``,
``robot`` (status, inject, launch), ``shapes``, ``experiment`` and ``bench``. Parsing
lives here; each command builds a frozen config and calls the function of
:mod:`orchestrator.api` behind it, which knows nothing of typer. Bad input exits 2 with
what was wrong and where, before anything starts."""
from __future__ import annotations

import typer

from orchestrator.cli.bench import bench_app
from orchestrator.cli.common import Terminated, terminate_as_interrupt
from orchestrator.cli.consensus import consensus
from orchestrator.cli.experiment import experiment_app
from orchestrator.cli.robot import inject, launch, status
from orchestrator.cli.run import run
from orchestrator.cli.shapes import shapes

# Plain help (no rich markup): rich would print "sensor:ID:stuck" as "sensor🆔stuck", which
# a user who copies it cannot run.
app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  rich_markup_mode=None,
                  help="Decentralized direction agreement, phase coordination and crawling "
                       "for amorphous 2D modular robots.")
for command in (consensus, run, status, inject, launch, shapes):
    app.command()(command)
app.add_typer(experiment_app, name="experiment")
app.add_typer(bench_app, name="bench")


def main() -> None:
    terminate_as_interrupt()
    try:
        app()
    except SystemExit as exc:
        # typer ends an interrupted command with 130; one ended by SIGTERM exits 143, as a
        # shell reports a process that SIGTERM ended.
        if exc.code == 130 and Terminated.received:
            raise SystemExit(143) from None
        raise
