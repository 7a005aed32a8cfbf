"""The ``dancestream`` command line.

Each command lives in ``dancestream/commands/<module>.py`` as a ``click.Command`` and is imported
only when used, so ``dancestream --help`` stays fast.
"""
from __future__ import annotations

import importlib
import sys

import click

from dancestream.errors import DanceError

#: command name -> "module:attribute" of its click.Command
COMMANDS: dict[str, str] = {
    "demo": "dancestream.commands.pipeline:demo",
    "synth": "dancestream.commands.pipeline:synth",
    "ingest": "dancestream.commands.pipeline:ingest",
    "run": "dancestream.commands.pipeline:run",
    "status": "dancestream.commands.pipeline:status",
    "evaluate": "dancestream.commands.pipeline:evaluate",
    "bench": "dancestream.commands.bench:bench",
    "query": "dancestream.commands.content:query",
    "show": "dancestream.commands.content:show",
    "plot": "dancestream.commands.content:plot",
    "render": "dancestream.commands.content:render",
    "export": "dancestream.commands.content:export",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(n for n in COMMANDS if self._available(n))

    @staticmethod
    def _available(name: str) -> bool:
        mod = COMMANDS[name].split(":")[0]
        return importlib.util.find_spec(mod) is not None

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS or not self._available(name):
            return None
        mod, attr = COMMANDS[name].split(":")
        return getattr(importlib.import_module(mod), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Multi-view dance capture: take folders in, a queryable Zarr store out."""
    ctx.obj = {"debug": debug}


def main(argv: list[str] | None = None) -> int:
    """Entry point: runs the CLI, printing one line and exiting non-zero on errors."""
    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args
    try:
        cli.main(args=args, prog_name="dancestream", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("dancestream: aborted", err=True)
        return 130
    except click.ClickException as e:
        e.show()
        return e.exit_code
    except click.exceptions.Exit as e:
        return e.exit_code
    except DanceError as e:
        if debug:
            raise
        click.echo(f"dancestream: error: {e}", err=True)
        return 1
    except KeyboardInterrupt:
        click.echo("dancestream: interrupted", err=True)
        return 130
    except Exception as e:  # noqa: BLE001 - the CLI's promise: one line unless --debug
        if debug:
            raise
        msg = str(e).splitlines()[0] if str(e) else ""
        click.echo(f"dancestream: error: {type(e).__name__}: {msg} (rerun with --debug for details)", err=True)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


def run_main() -> None:
    """Console-script entry point."""
    sys.exit(main())
