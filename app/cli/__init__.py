"""The `preflab` command: each room contributes its own group or commands."""

from __future__ import annotations

import sys

import click

from app.cli.bench import bench_group
from app.cli.campaign import campaign_group
from app.cli.data import COMMANDS as DATA_COMMANDS
from app.cli.pairs import pairs_group
from app.runtime.serve import serve_command


@click.group()
@click.version_option(package_name="preflab")
def cli() -> None:
    """PrefLab: preference labeling for preference-based RL."""


cli.add_command(bench_group)
cli.add_command(serve_command)
cli.add_command(pairs_group)
cli.add_command(campaign_group)
for _command in DATA_COMMANDS:
    cli.add_command(_command)


def main() -> None:
    """Console-script entry point: one-line errors on stderr, exit code 1, no traceback for bad input."""
    try:
        cli(standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except (ValueError, MemoryError, FileNotFoundError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
