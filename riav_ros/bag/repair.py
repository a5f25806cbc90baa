"""riav-bag-repair: a cut MCAP file (recorder killed, disk full, copy cut short) made whole again.

    riav-bag-repair FILE -o OUT.mcap [--overwrite]
    riav-bag-repair FILE --in-place

A file whose writer died keeps its data section but lacks the summary, the footer and the closing magic.
Streaming readers and BagReader read it; ``mcap.reader.make_reader`` and every tool that seeks to the footer
first refuse it. This tool reads every complete record of FILE in file order (a chunk cut by the end of the
file is salvaged up to its last complete record, as BagReader does) and writes them with the ``mcap``
library's Writer into a new, complete file: the same header (profile, library), schemas, channels (with
their metadata), messages (log time, publish time, sequence), metadata and attachment records, chunked with
the input's compression (zstd when the input has no chunk), followed by the summary, the footer and the
magic. Schema and channel ids are renumbered; what refers to them follows.

* ``-o OUT`` writes a new file; an existing OUT (a symlink too) is refused unless ``--overwrite``, which
  replaces the name OUT and never writes through a link at it. OUT must not be FILE.
* ``--in-place`` replaces FILE, only after the new file is complete, fsynced and verified (``make_reader``
  reads its summary and every message, and the count matches), and only if FILE did not change meanwhile.
  Refused for a symlink, and for a file damaged anywhere but at its end (garbage, a corrupt chunk): the
  repaired copy would lack what lies behind the damage, so write it with ``-o`` and keep FILE.
* Both write a temporary file beside the destination (``tempfile.mkstemp``) and move it into place
  (``os.replace``; without ``--overwrite`` a hard link, which fails if OUT appeared meanwhile). Ctrl-C or
  SIGTERM stops the repair and removes the temporary file; FILE and OUT are left as they were.
* A complete FILE (closing magic, a footer, a summary that parses and passes its CRC) is left alone.

Exit status: 0 repaired or nothing to do, 1 the repair could not be written or verified (I/O error, disk
full), 2 bad usage or input (not an MCAP file, refused output), 130 interrupted.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import mmap
import os
import stat
import sys
import tempfile
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator, Sequence

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Footer, Header, McapRecord, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from riav_core.atomic_file import place_file
from riav_core.stop_signal import INTERRUPTED_EXIT_CODE, StopRequest
from riav_core.text import clip_repr

from riav_ros.bag.mcap_records import FOOTER_SIZE, MAGIC, Corrupt, chunk_header, chunk_records, is_opcode, read_record
from riav_ros.bag.output_safety import refuse_overlap

__all__ = ["RepairError", "VerificationError", "Scan", "is_complete", "repair", "main"]

_TOP_LEVEL = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA)  # records outside chunks we copy
_IN_CHUNK = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)
_COMPRESSION = {"": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
_CHUNK_SIZE = 4 << 20  # as BagWriter's default
_PLAUSIBLE_LENGTH = 1 << 40  # a record claiming more is garbage, not a record the end of the file cut


class RepairError(ValueError):
    """FILE cannot be repaired as asked (not an MCAP, a refused output)."""


class VerificationError(RepairError):
    """The repaired copy did not read back as written; nothing was moved into place."""


@dataclass
class Scan:
    """What reading FILE found: records kept, where and how it ends, and any damage before its end."""

    size: int
    messages: int = 0
    salvaged: int = 0                    # messages recovered from a chunk the end of the file cut short
    end: int = 0                         # byte where the readable data stops
    how: str = ""                        # how the file ends there (with the byte), for the report
    damage: list[str] = field(default_factory=list)
    dropped: Counter[str] = field(default_factory=Counter)
    compression: str = "zstd"

    @property
    def lossless(self) -> bool:
        """True when every record up to the cut was copied: replacing FILE loses nothing readable."""
        return not self.damage and not self.dropped

    def stop(self, pos: int, how: str) -> None:
        self.end, self.how = pos, how


# ------------------------------------------------------------------------------------------- reading

def _read_with(cls: Any, data: Any, pos: int, end: int) -> McapRecord | None:
    """A record the project's bounded reader does not decode (Header, Attachment), by the library's class."""
    try:
        return cls.read(ReadDataStream(io.BytesIO(bytes(data[pos + 9:end]))))
    except Exception:  # noqa: BLE001 - a damaged record raises whatever its parse meets
        return None


def _chunk_contents(data: bytes, partial: bool, scan: Scan, where: str) -> Iterator[McapRecord]:
    """Schema, Channel and Message records of one chunk's uncompressed records."""
    pos, n = 0, len(data)
    while pos < n:
        try:
            _, record, pos = read_record(data, pos, n, decode=_IN_CHUNK)
        except Corrupt:
            if not partial:
                scan.damage.append(f"{where}: malformed records after byte {pos} of the chunk; the rest skipped")
            return
        if record is not None:
            yield record


def _first_compression(mm: Any, size: int) -> str:
    """The compression of the first chunk (walking record headers only), 'zstd' when there is none."""
    pos = len(MAGIC)
    while size - pos >= 9 and is_opcode(mm[pos]):
        if mm[pos] == Opcode.CHUNK:
            hdr = chunk_header(mm, pos, size)
            return hdr.compression if hdr is not None else "zstd"
        if mm[pos] in (Opcode.DATA_END, Opcode.FOOTER):
            break
        pos += 9 + int.from_bytes(mm[pos + 1:pos + 9], "little")
    return "zstd"


def _records(mm: Any, scan: Scan) -> Iterator[McapRecord]:
    """Every complete record of the data section in file order; ``scan`` says where and why it stops."""
    size, pos = scan.size, len(MAGIC)
    while True:
        if pos >= size:
            return scan.stop(pos, "the file ends after a complete record (all of it recovered)")
        if size - pos < 9:
            return scan.stop(pos, f"the file ends inside a record header at byte {pos}")
        op = mm[pos]
        length = int.from_bytes(mm[pos + 1:pos + 9], "little")
        end = pos + 9 + length
        if not is_opcode(op) or (end > size and length >= _PLAUSIBLE_LENGTH):
            scan.damage.append(f"byte {pos}: unreadable bytes (no MCAP record); nothing after them recovered")
            return scan.stop(pos, f"unreadable bytes at byte {pos}")
        if op == Opcode.CHUNK:
            hdr = chunk_header(mm, pos, size)
            if hdr is None:
                if end > size:
                    return scan.stop(pos, f"the file ends inside a chunk header at byte {pos}")
                scan.damage.append(f"byte {pos}: a damaged chunk header; nothing after it recovered")
                return scan.stop(pos, f"a damaged chunk header at byte {pos}")
            partial = end > size
            try:
                data = chunk_records(hdr, mm[hdr.records_pos:min(size, end)], partial)
            except Exception as exc:  # noqa: BLE001 - zstd/lz4 and the CRC check raise their own error types
                if partial:
                    return scan.stop(pos, f"the file ends inside the chunk at byte {pos}, whose readable part does "
                                     "not decompress")
                scan.damage.append(f"byte {pos}: a corrupt chunk ({clip_repr(str(exc))}), skipped")
                pos = end
                continue
            before = scan.messages
            yield from _chunk_contents(data, partial, scan, f"byte {pos}")
            if partial:
                scan.salvaged = scan.messages - before
                return scan.stop(pos, f"the file ends inside the chunk at byte {pos} ({scan.salvaged} complete "
                                 "messages of it recovered)")
            pos = end
            continue
        if end > size:
            return scan.stop(pos, f"the file ends inside a record at byte {pos}")
        if op in (Opcode.DATA_END, Opcode.FOOTER):
            return scan.stop(pos, f"the data section is whole; the summary or footer after byte {pos} is "
                             "missing or damaged")
        if op in (Opcode.HEADER, Opcode.ATTACHMENT):
            record = _read_with(Header if op == Opcode.HEADER else Attachment, mm, pos, end)
        else:
            try:
                record = read_record(mm, pos, end, decode=_TOP_LEVEL)[1]
            except Corrupt:
                record = None
            else:
                if record is None:  # an index or another record the new file rebuilds or does not need
                    pos = end
                    continue
        if record is None:
            scan.damage.append(f"byte {pos}: a damaged record (opcode {op:#04x}), skipped")
        else:
            yield record
        pos = end


# ------------------------------------------------------------------------------------------- writing

class _Copier:
    """Registers FILE's schemas and channels with the Writer (new ids) and copies the records that use them."""

    def __init__(self, writer: Writer, scan: Scan) -> None:
        self.writer, self.scan = writer, scan
        self.schemas: dict[int, int] = {0: 0}  # FILE's id -> the new file's; 0 is "no schema" in both
        self.channels: dict[int, int] = {}

    def take(self, record: McapRecord) -> None:
        w, scan = self.writer, self.scan
        if isinstance(record, Message):
            cid = self.channels.get(record.channel_id)
            if cid is None:
                scan.dropped["message on an unknown channel"] += 1
                return
            w.add_message(channel_id=cid, log_time=record.log_time, data=record.data,
                          publish_time=record.publish_time, sequence=record.sequence)
            scan.messages += 1
        elif isinstance(record, Schema):
            if record.id not in self.schemas:  # the first definition of an id wins, as in BagReader
                self.schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id in self.channels:
                return
            schema_id = self.schemas.get(record.schema_id)
            if schema_id is None:
                scan.dropped["channel without its schema"] += 1
                return
            self.channels[record.id] = w.register_channel(record.topic, record.message_encoding, schema_id,
                                                          dict(record.metadata))
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            w.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)


def _copy(source: Path, out: IO[bytes]) -> Scan:
    """Write the complete MCAP of what ``source`` holds to ``out``; the Scan says what it held."""
    with open(source, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        scan = Scan(size, compression=_first_compression(mm, size))
        records = _records(mm, scan)
        first = next(records, None)
        header = first if isinstance(first, Header) else Header(profile="", library="")
        writer = Writer(out, chunk_size=_CHUNK_SIZE, compression=_COMPRESSION[scan.compression])
        writer.start(profile=header.profile, library=header.library or "riav-bag-repair")
        copier = _Copier(writer, scan)
        if first is not None and not isinstance(first, Header):
            copier.take(first)
        for record in records:
            copier.take(record)
        writer.finish()
        return scan
    finally:
        mm.close()


def _verify(path: Path, expected: int) -> None:
    """RepairError unless ``make_reader`` reads the summary and exactly ``expected`` messages of ``path``."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        counted = summary.statistics.message_count if summary is not None and summary.statistics else None
        read = sum(1 for _ in reader.iter_messages(log_time_order=False))
    if counted != expected or read != expected:
        raise VerificationError(f"verification failed: wrote {expected} messages, the summary counts {counted}, "
                          f"make_reader reads {read}")


def is_complete(path: Path) -> bool:
    """True if ``path`` ends with a footer and the magic, and its summary (if any) parses and passes its CRC."""
    size = path.stat().st_size
    if size < 2 * len(MAGIC) + FOOTER_SIZE:
        return False
    with open(path, "rb") as fh:
        fh.seek(size - len(MAGIC) - FOOTER_SIZE)
        tail = fh.read()
        if tail[-len(MAGIC):] != MAGIC:
            return False
        try:
            footer = read_record(tail, 0, FOOTER_SIZE)[1]
        except Corrupt:
            return False
        if not isinstance(footer, Footer):
            return False
        if footer.summary_start:
            if not len(MAGIC) <= footer.summary_start <= size - len(MAGIC) - FOOTER_SIZE:
                return False
            fh.seek(footer.summary_start)
            summary = fh.read(size - len(MAGIC) - footer.summary_start - 4)  # up to the footer's CRC field
            if footer.summary_crc and zlib.crc32(summary) != footer.summary_crc:
                return False
        fh.seek(0)
        try:
            make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 - a damaged summary raises whatever its parse meets
            return False
    return True


# ------------------------------------------------------------------------------------------- placing

def _move_into_place(tmp: Path, dest: Path, replace: bool) -> None:
    """``tmp`` becomes ``dest``: renamed over it with ``replace``, else linked (fails if ``dest`` exists)."""
    try:
        place_file(tmp, dest, exclusive=not replace)
    except FileExistsError:
        raise RepairError(f"{dest} already exists (pass --overwrite to replace it)") from None


def _fingerprint(st: os.stat_result) -> tuple[int, int, int, int]:
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def repair(source: str | os.PathLike, dest: str | os.PathLike, overwrite: bool = False) -> Scan:
    """Write the repaired ``source`` to ``dest`` (``dest == source``: in place); see the module docstring.

    RepairError for a refused input or output; OSError when the file cannot be written; KeyboardInterrupt
    passes through after the temporary file is removed."""
    source, dest = Path(source), Path(dest)
    in_place = dest == source
    before = _check(source, dest, overwrite, in_place)
    fd, name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    tmp = Path(name)
    try:
        with os.fdopen(fd, "wb") as out:
            os.fchmod(out.fileno(), stat.S_IMODE(before.st_mode))
            scan = _copy(source, out)
            out.flush()
            os.fsync(out.fileno())
        _verify(tmp, scan.messages)
        if in_place:
            if not scan.lossless:
                found = "; ".join(scan.damage[:2]) or _dropped(scan)
                raise RepairError(f"{source} is damaged before its end ({found}); not replacing it: write the "
                                  "repair with -o and keep the original")
            if _fingerprint(os.lstat(source)) != _fingerprint(before):
                raise RepairError(f"{source} changed while it was repaired (is a recorder still writing it?); "
                                  "not replacing it")
        _move_into_place(tmp, dest, replace=in_place or overwrite)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return scan


def _check(source: Path, dest: Path, overwrite: bool, in_place: bool) -> os.stat_result:
    """Refuse what the repair must not read or write; the input's stat for the later checks."""
    if not os.path.lexists(source):
        raise RepairError(f"no file at {source}")
    if in_place and source.is_symlink():
        raise RepairError(f"{source} is a symlink; --in-place never writes through links: repair its target, "
                          "or write with -o")
    if source.is_dir():
        raise RepairError(f"{source} is a directory; pass the .mcap file inside it")
    st = source.stat()
    if not stat.S_ISREG(st.st_mode):
        raise RepairError(f"{source} is not a regular file")
    with open(source, "rb") as fh:
        head = fh.read(len(MAGIC))
    if head != MAGIC:
        raise RepairError(f"{source} is not an MCAP file (it does not start with the MCAP magic)")
    if not in_place:
        try:
            refuse_overlap([source], [dest])
        except ValueError:
            raise RepairError(f"OUT {dest} is FILE {source}; pass --in-place to replace FILE") from None
        if dest.is_dir():
            raise RepairError(f"OUT {dest} is a directory; pass a file path")
        if os.path.lexists(dest) and not overwrite:
            raise RepairError(f"{dest} already exists (pass --overwrite to replace it)")
        if not dest.parent.is_dir():
            raise RepairError(f"no directory {dest.parent} for OUT")
    return st


def _dropped(scan: Scan) -> str:
    return ", ".join(f"{n} {what}" for what, n in scan.dropped.items())


def report(source: Path, dest: Path, scan: Scan) -> str:
    """The lines riav-bag-repair prints after a repair."""
    lines = [f"riav-bag-repair: {source}: {scan.messages} messages recovered from {scan.size} bytes; {scan.how}"]
    lines += [f"  damage: {d}" for d in scan.damage[:5]]
    if len(scan.damage) > 5:
        lines.append(f"  damage: {len(scan.damage) - 5} more places")
    if scan.dropped:
        lines.append(f"  not copied: {_dropped(scan)}")
    lines.append(f"  wrote {dest} (complete MCAP, {scan.compression or 'uncompressed'} chunks, summary verified "
                 "by make_reader)")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- CLI

def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="riav-bag-repair", description="Give a cut MCAP file (writer killed, disk "
                                 "full) its summary and footer again, so that strict readers (mcap's make_reader, "
                                 "tools that seek to the footer) open it.")
    ap.add_argument("file", type=Path, help="the cut .mcap file")
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("-o", "--output", type=Path, help="write the repaired file here (a new path)")
    where.add_argument("--in-place", action="store_true",
                       help="replace FILE, once the repaired copy is complete and verified")
    ap.add_argument("--overwrite", action="store_true", help="with -o: replace OUT if it exists")
    args = ap.parse_args(argv)
    if args.overwrite and args.in_place:
        ap.error("--overwrite goes with -o, not --in-place")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point; see the module docstring for options and exit status."""
    args = _parse_args(argv)
    source: Path = args.file
    dest: Path = source if args.in_place else args.output
    try:
        _check(source, dest, args.overwrite, args.in_place)
        if is_complete(source):
            print(f"riav-bag-repair: {source} is complete (footer, summary and magic intact); nothing written")
            return 0
    except RepairError as err:
        print(f"riav-bag-repair: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"riav-bag-repair: cannot read {source}: {err.strerror or err}", file=sys.stderr)
        return 2
    try:
        with StopRequest().installed():
            scan = repair(source, dest, overwrite=args.overwrite)
    except KeyboardInterrupt:
        print(f"riav-bag-repair: interrupted; {source} untouched, nothing written", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    except VerificationError as err:
        print(f"riav-bag-repair: {err}; {source} untouched, nothing written", file=sys.stderr)
        return 1
    except RepairError as err:
        print(f"riav-bag-repair: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"riav-bag-repair: could not write {dest}: {err.strerror or err}; {source} untouched", file=sys.stderr)
        return 1
    print(report(source, dest, scan))
    return 0


if __name__ == "__main__":
    sys.exit(main())
