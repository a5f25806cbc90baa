"""Second spellings of command-line flags: accepted, parsed like the flag they stand for, left out of --help.

Why: every concept has one flag name across the tools (docs/replay.md, "Names used across the tools"), and
commands already written in scripts and notes with another spelling must keep running.
"""
from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_hidden_alias"]


def add_hidden_alias(container: Any, alias: str, action: argparse.Action) -> argparse.Action:
    """Add ``alias`` to ``container`` (a parser or argument group) as another spelling of ``action``'s flag.

    It fills the same destination with the same type, nargs and choices; its default is SUPPRESS, so the
    flag's own default stands when neither is given, and the last of the two on a command line wins.
    """
    return container.add_argument(alias, dest=action.dest, type=action.type, nargs=action.nargs,
                                  choices=action.choices, metavar=action.metavar,
                                  default=argparse.SUPPRESS, help=argparse.SUPPRESS)
