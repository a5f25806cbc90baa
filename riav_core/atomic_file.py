"""Writing a file so that its name always holds a whole file: the old one or the new one, never half of one.

The bytes go to a fresh temporary file created beside the target (``tempfile.mkstemp``: a new, unpredictable
name, opened with O_EXCL, so a symlink planted at any temporary name is never followed), are flushed to disk,
and the temporary file is renamed over the target (``os.replace``, atomic on POSIX). A symlink or hard link at
the target itself is replaced, and the file it pointed to keeps its bytes. A write that fails part-way, or a
process killed during it, leaves the target as it was (a kill -9 can leave a ``.NAME.*.tmp`` file behind).
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable


__all__ = ["place_file", "replace_file", "write_bytes_atomically", "torch_save_atomically"]


def _umask() -> int:
    """The process's umask (read back at once; Python has no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give a new file; mkstemp's own is 0600


def place_file(tmp: str | os.PathLike, path: str | os.PathLike, *, exclusive: bool = False) -> None:
    """Move the finished temporary file ``tmp`` (beside ``path``) to ``path``.

    Renamed over ``path`` by default; with ``exclusive`` hard-linked instead, which fails with
    FileExistsError if anything appeared at ``path`` meanwhile (a file system without hard links, FAT or
    exFAT, gets a check and a rename). The directory entry is then flushed to disk where the system allows.
    """
    tmp, path = Path(tmp), Path(path)
    if not exclusive:
        os.replace(tmp, path)
    else:
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise FileExistsError(f"{path} already exists") from None
        except OSError:
            if os.path.lexists(path):
                raise FileExistsError(f"{path} already exists") from None
            os.replace(tmp, path)
        else:
            os.unlink(tmp)
    with contextlib.suppress(OSError):  # not every file system lets a directory be opened for fsync
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def replace_file(path: str | os.PathLike, write: Callable[[BinaryIO], None], *, exclusive: bool = False) -> Path:
    """Create or replace ``path`` with what ``write`` writes into the open (binary) temporary file.

    ``exclusive``: never replace an existing ``path`` (FileExistsError), even one that appears meanwhile.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
            os.fchmod(handle.fileno(), _FILE_MODE)
        place_file(tmp, path, exclusive=exclusive)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def write_bytes_atomically(path: str | os.PathLike, data: bytes, *, exclusive: bool = False) -> Path:
    """``data`` at ``path`` through replace_file."""
    return replace_file(path, lambda handle: handle.write(data), exclusive=exclusive)


def torch_save_atomically(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)`` through replace_file."""
    import torch  # here, so the byte writers above serve the bag tools without loading torch

    return replace_file(path, lambda handle: torch.save(obj, handle))
