"""Options that several subcommands share, spelled once."""

from __future__ import annotations

import argparse


def add_set_option(parser: argparse.ArgumentParser, help: str) -> None:  # noqa: A002 - argparse's name
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides`` (a list of strings, empty by default)."""
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=help)
