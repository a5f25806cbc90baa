"""Where a tool may write, and how, so that it never loses what it did not write.

The rules every writer in riav_ros follows (BagWriter, riav-replay, the evaluation files):

* A path that exists — a file, a directory that is not empty, a symlink, even a dangling one — is refused
  unless ``overwrite`` is asked for; with it, only the paths the run itself writes are replaced.
* Replacing a path never writes through it: small files go to a fresh temporary file in the same directory
  that is then renamed over the path (``os.replace``, atomic on POSIX), so a symlink or hard link at the
  path is replaced, and the file it pointed to keeps its bytes; a reader sees the old or the new file, never
  half of one.
* An output that is the input, lies inside it or contains it (after resolving symlinks) is refused, with or
  without ``overwrite``.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterable

from riav_core.atomic_file import write_bytes_atomically

__all__ = ["UnsafeOutputError", "bag_files", "check_bag_output", "check_output_dir", "refuse_existing",
           "refuse_overlap", "prepare_output_dir", "write_atomically"]

_SHOWN = 3  # names listed in a refusal; the rest is counted


class UnsafeOutputError(ValueError):
    """An output would overwrite or delete the input."""


def bag_files(path: Path, bare_file: bool) -> list[Path]:
    """The files a BagWriter at ``path`` writes: the bare file, or ``<dir>/<name>_0.mcap`` and metadata.yaml."""
    return [path] if bare_file else [path / f"{path.name}_0.mcap", path / "metadata.yaml"]


def _names(paths: list[Path]) -> str:
    shown = ", ".join(p.name for p in paths[:_SHOWN])
    return shown + (f" and {len(paths) - _SHOWN} more" if len(paths) > _SHOWN else "")


def refuse_existing(paths: Iterable[Path], overwrite: bool) -> None:
    """FileExistsError for the first path that exists (a symlink counts, even a dangling one) unless overwrite."""
    if overwrite:
        return
    for path in paths:
        if os.path.lexists(path):
            raise FileExistsError(f"{path} already exists (pass --overwrite / overwrite=True to replace it)")


def check_bag_output(path: Path, bare_file: bool, overwrite: bool) -> None:
    """Raise unless a BagWriter may write at ``path``; a bag directory holding other files is never touched."""
    if bare_file:
        if path.is_dir():
            raise IsADirectoryError(f"bag output {path} is a directory; pass a file path for a bare bag")
        refuse_existing([path], overwrite)
        return
    if os.path.lexists(path) and not path.is_dir():
        raise FileExistsError(f"bag output {path} exists and is not a directory")
    if not path.is_dir():
        return
    ours = bag_files(path, bare_file)
    others = sorted(entry for entry in path.iterdir() if entry not in ours)
    if others:
        raise FileExistsError(f"bag output {path} holds files this bag would not replace ({_names(others)}); "
                              "not deleting them: pass an empty or new directory")
    refuse_existing(ours, overwrite)


def refuse_overlap(inputs: Iterable[Path], outputs: Iterable[Path]) -> None:
    """UnsafeOutputError if an output is, lies inside or contains an input, symlinks resolved."""
    resolved = [Path(p).resolve() for p in inputs]
    for output in outputs:
        target = Path(output).resolve()
        for source in resolved:
            if target == source or source in target.parents or target in source.parents:
                raise UnsafeOutputError(f"OUTPUT {output} must not be the INPUT bag, lie inside it or contain it "
                                        f"(it resolves to {target}, the input to {source})")


def check_output_dir(path: Path, overwrite: bool) -> None:
    """Raise unless files may be written into the directory ``path``: it is missing, empty, or overwrite."""
    if path.is_symlink() or (path.exists() and (not path.is_dir() or any(path.iterdir()))):
        refuse_existing([path], overwrite)


def prepare_output_dir(path: Path, overwrite: bool, replaced: re.Pattern[str] | None = None) -> Path:
    """Make ``path`` a real directory to write into (check_output_dir first).

    With ``overwrite`` a symlink or file at ``path`` is replaced by a directory (a link's target is not
    touched) and, in an existing directory, the files whose names match ``replaced`` (those an earlier run
    of the same tool wrote) are removed; any other file stays.
    """
    check_output_dir(path, overwrite)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        path.unlink()
    elif path.is_dir() and replaced is not None:
        for entry in path.iterdir():
            if replaced.fullmatch(entry.name) and not entry.is_dir():
                entry.unlink()
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_atomically(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> Path:
    """Write ``data`` to a temporary file beside ``path``, fsync it, then move it to ``path``.

    Without ``overwrite`` an existing ``path``, even one that appears meanwhile, is never replaced.
    """
    try:
        return write_bytes_atomically(path, data, exclusive=not overwrite)
    except FileExistsError:
        raise FileExistsError(f"{path} already exists (pass --overwrite / overwrite=True to replace it)") from None
