"""The ``dve`` command line: argument parsing that dispatches to the subsystems."""

from __future__ import annotations

import click

from dve import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="dve")
def cli() -> None:
    """dve: a distributed virtual environment speaking DIS 7 over UDP multicast."""


def main() -> None:
    """Console-script entry point."""
    cli()
