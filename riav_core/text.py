"""Bounded echoes of values in messages: input from a file, a message or a command line is never repeated whole.

A YAML alias bomb of 1 KB expands to millions of list items, and a ROS message can carry a megabyte in a
string field; an error message that repeats such a value with ``{value!r}`` grows to the same size.
"""
from __future__ import annotations

import reprlib

__all__ = ["clip_repr", "first_line"]

_REPR = reprlib.Repr()  # containers and strings are cut while the repr is built, never after
_REPR.maxlevel = 3
_REPR.maxtuple = _REPR.maxlist = _REPR.maxarray = _REPR.maxset = _REPR.maxfrozenset = _REPR.maxdeque = 8
_REPR.maxdict = 4
_REPR.maxstring = 60
_REPR.maxlong = 40
_REPR.maxother = 60


def clip_repr(value: object, limit: int = 80) -> str:
    """``repr(value)`` for a message, at most ``limit`` characters (``...`` marks a cut)."""
    text = _REPR.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def first_line(exc: BaseException, limit: int = 200) -> str:
    """An exception's first line for a log or status, at most ``limit`` characters (its type if it has no text)."""
    text = str(exc).strip()
    return text.splitlines()[0][:limit] if text else type(exc).__name__
