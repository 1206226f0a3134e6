"""`harvest`: entry point. Sub-commands are registered by the modules that own them; errors
and exit statuses follow harvest_cli.errors (one line on stderr, exit 2; 1 is a failed gate)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from harvest_cli.errors import EXIT_ERROR, OneLineParser, run_command

DESCRIPTION = """\
harvest: robustness evaluation of multi-agent data-harvesting policies.

Typical use:
  harvest presets                                   list the built-in scenarios
  harvest presets show paper-4-targets --out s.json write one as a scenario file
  harvest attacks                                   attacks, their settings and defaults
  harvest policy init --scenario preset:paper-4-targets --out p.safetensors
  harvest evaluate --scenario preset:paper-4-targets --policy p.safetensors \\
      --attack uniform pgd --epsilon 0.025 0.05 --episodes 100 --out report.json
  harvest serve                                     start the HTTP service (SQLite, 2 workers)
  HARVEST_TOKEN=... harvest remote evaluate --url http://127.0.0.1:8000 ...   the same, on a server

Run `harvest COMMAND --help` for each command. Semantics: docs/SPEC.md."""

# Modules that add sub-commands: (module, why it may be absent from a partial install).
COMMAND_MODULES = (
    "harvest_cli.core_commands",
    "harvest_cli.catalog_commands",
    "harvest_cli.report_commands",
    "harvest_cli.train_command",
    "harvest_cli.service_commands",
    "harvest_cli.remote_commands",
    "harvest_cli.plan_commands",
    "harvest_cli.scenario_commands",
)


def build_parser() -> argparse.ArgumentParser:
    from harvest_core import __version__

    parser = OneLineParser(
        prog="harvest", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"harvest {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:  # a real missing dependency: say so, don't hide it
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_ERROR
    return run_command(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
