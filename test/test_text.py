"""Bounded echoes: what error messages and statuses repeat of a value or an exception is capped."""
from __future__ import annotations

from riav_core.text import clip_repr, first_line


def test_clip_repr_cuts_long_values_and_marks_the_cut():
    assert clip_repr("abc") == "'abc'"
    long = clip_repr("x" * 10_000, limit=80)
    assert len(long) <= 80 and "..." in long
    assert len(clip_repr(list(range(1_000_000)))) <= 80   # cut while the repr is built


def test_first_line_keeps_one_line_of_at_most_the_limit():
    assert first_line(ValueError("bad input\nsecond line")) == "bad input"
    assert first_line(RuntimeError("y" * 500)) == "y" * 200
    assert first_line(RuntimeError("y" * 500), limit=10) == "y" * 10
    assert first_line(KeyError()) == "KeyError"            # no text: the type names it
    assert first_line(OSError("  \n  ")) == "OSError"
