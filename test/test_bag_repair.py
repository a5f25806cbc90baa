"""riav-bag-repair: a cut MCAP becomes a complete one that strict readers (make_reader, rosbags) open.

The cut files are what a killed writer leaves: the bytes of a finished recording up to some offset (a
kill -9 leaves a prefix of the file, since every write goes to the OS at once), and one file from a writer
process really killed with SIGKILL.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from geometry_msgs.msg import PoseStamped
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image

from riav_ros.bag import BagReader, BagWriter
from riav_ros.bag import repair as repair_module
from riav_ros.bag.repair import main as repair_main
from riav_ros.tools.replay import ReplaySummary

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
N = 30                      # frames: an image and a pose each, 60 messages in about a dozen chunks
T0 = 1_700_000_000_000_000_000


def _image(i: int) -> Image:
    img = Image(height=4, width=8, encoding="rgb8", step=24)
    img.data = bytes((i * 7 + k) % 256 for k in range(96))
    img.header.frame_id = f"frame_{i:03d}"  # makes every payload unique, so it can be found in the file
    return img


def _pose(i: int) -> PoseStamped:
    pose = PoseStamped()
    pose.header.frame_id = f"pose_{i:03d}"
    pose.pose.position.x = 0.25 * i
    return pose


def _record(path: Path, compression: str = "zstd") -> None:
    with BagWriter(path, compression=compression, chunk_size=1024) as w:
        for i in range(N):
            w.write("/cam/image_raw", _image(i), T0 + 100 * i, publish_time_ns=T0 + 100 * i + 7)
            w.write("/cam/pose", _pose(i), T0 + 100 * i + 1, publish_time_ns=T0 + 100 * i + 9)


def _library_messages(path: Path) -> list[tuple[str, int, int, int, bytes]]:
    """(topic, log time, publish time, sequence, CDR) in file order, read by the mcap library's make_reader."""
    with open(path, "rb") as fh:
        return [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, ch, m in make_reader(fh).iter_messages(log_time_order=False)]


def _chunks(path: Path) -> list[tuple[int, int]]:
    """(start, end) byte of every chunk of a complete file, from its chunk index."""
    with open(path, "rb") as fh:
        return [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length)
                for c in make_reader(fh).get_summary().chunk_indexes]


def _strict_reader_refuses(path: Path) -> None:
    with open(path, "rb") as fh, pytest.raises(McapError):
        make_reader(fh).get_summary()


@pytest.fixture
def full(tmp_path: Path) -> Path:
    path = tmp_path / "full.mcap"
    _record(path)
    return path


def _cut(full: Path, dest: Path, at: int) -> Path:
    dest.write_bytes(full.read_bytes()[:at])
    return dest


# ------------------------------------------------------------------------------------------- repairing

@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_a_file_cut_inside_a_chunk_is_repaired_into_one_that_make_reader_opens(tmp_path, compression, capsys):
    full = tmp_path / "full.mcap"
    _record(full, compression)
    ref, data = _library_messages(full), full.read_bytes()
    with open(full, "rb") as fh:
        index = make_reader(fh).get_summary().chunk_indexes
    assert len(ref) == 2 * N and len(index) >= 6
    start = index[4].chunk_start_offset
    at = start + index[4].chunk_length // 2
    cut = _cut(full, tmp_path / "cut.mcap", at)
    _strict_reader_refuses(cut)

    assert repair_main([str(cut), "-o", str(tmp_path / "fixed.mcap")]) == 0
    out = capsys.readouterr().out
    got = _library_messages(tmp_path / "fixed.mcap")
    whole_chunks = sum(1 for m in ref if m[1] <= index[3].message_end_time)  # log times rise in file order
    if compression == "none":
        # stored as they are: a message is whole iff its payload (the record's last field) ends by the cut
        assert len(got) == sum(1 for m in ref if data.find(m[4]) + len(m[4]) <= at) > whole_chunks
    else:
        assert len(got) == whole_chunks  # a compressed block cut in the middle yields nothing
    assert got == ref[:len(got)]  # payloads, log and publish times, sequence numbers, in file order
    assert f"{len(got)} messages recovered from {at} bytes" in out and f"inside the chunk at byte {start}" in out
    with open(tmp_path / "fixed.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(got)
        assert {c.compression for c in summary.chunk_indexes} == {"" if compression == "none" else compression}
        assert reader.get_header().profile == "ros2"
        assert _channels(tmp_path / "fixed.mcap") == _channels(full)
    assert cut.read_bytes() == data[:at]  # the input is untouched


def _channels(path: Path) -> dict[str, tuple[str, str, bytes, dict[str, str]]]:
    """topic -> (encoding, schema name, schema text, channel metadata), from the summary of a complete file."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return {c.topic: (c.message_encoding, summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].data,
                      dict(c.metadata)) for c in summary.channels.values()}


def test_rosbags_reads_the_repaired_file(full, tmp_path):
    from rosbags.highlevel import AnyReader
    with open(full, "rb") as fh:
        first = make_reader(fh).get_summary().chunk_indexes[2]
    cut = _cut(full, tmp_path / "cut.mcap", first.chunk_start_offset + 20)  # inside a chunk header
    assert repair_main([str(cut), "-o", str(tmp_path / "fixed.mcap")]) == 0
    with AnyReader([tmp_path / "fixed.mcap"]) as ar:
        seen = [(conn.topic, t, ar.deserialize(raw, conn.msgtype)) for conn, t, raw in ar.messages()]
    expected = [m for m in _library_messages(full) if m[1] <= _chunk_end_time(full, 1)]
    assert len(seen) == len(expected) > 0
    assert [(topic, t) for topic, t, _ in seen] == [(m[0], m[1]) for m in expected]
    images = [msg for topic, _, msg in seen if topic == "/cam/image_raw"]
    assert [bytes(m.data) for m in images] == [bytes(_image(i).data) for i in range(len(images))]
    assert [m.header.frame_id for m in images] == [f"frame_{i:03d}" for i in range(len(images))]


def _chunk_end_time(path: Path, i: int) -> int:
    with open(path, "rb") as fh:
        return make_reader(fh).get_summary().chunk_indexes[i].message_end_time


def test_a_recording_killed_with_sigkill_is_repaired(tmp_path):
    """A writer process really killed: 10 frames flushed, 3 more waiting in the open chunk (lost)."""
    path = tmp_path / "killed.mcap"
    script = (
        "import sys, time\n"
        "from geometry_msgs.msg import PoseStamped\n"
        "from riav_ros.bag import BagWriter\n"
        "w = BagWriter(sys.argv[1], chunk_size=64 << 20, flush_period_s=3600)\n"
        "for i in range(13):\n"
        "    p = PoseStamped(); p.pose.position.x = float(i)\n"
        "    w.write('/pose', p, 1000 + i)\n"
        "    if i == 9: w.flush()\n"
        "print('ready', flush=True)\n"
        "time.sleep(600)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen([sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == -signal.SIGKILL
    _strict_reader_refuses(path)
    assert repair_main([str(path), "--in-place"]) == 0
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary().statistics.message_count == 10
        poses = [deserialize_message(m.data, PoseStamped) for _, _, m in reader.iter_messages()]
    assert [p.pose.position.x for p in poses] == [float(i) for i in range(10)]


# -------------------------------------------------------------------------------------------- in place

def test_in_place_replaces_the_file_with_the_verified_repair_and_leaves_no_temporary_file(full, tmp_path, capsys):
    start, length = _chunk_span(full, 3)
    cut = _cut(full, tmp_path / "rec.mcap", start + length)  # after a whole chunk
    cut.chmod(0o640)
    inode = cut.stat().st_ino
    assert repair_main([str(cut), "--in-place"]) == 0
    assert "the file ends after a complete record" in capsys.readouterr().out
    got = _library_messages(cut)
    assert len(got) == sum(1 for m in _library_messages(full) if m[1] <= _chunk_end_time(full, 3))
    assert got == _library_messages(full)[:len(got)]
    assert cut.stat().st_ino != inode and (cut.stat().st_mode & 0o777) == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full.mcap", "rec.mcap"]
    # a second run finds it complete and writes nothing
    before = cut.stat()
    assert repair_main([str(cut), "--in-place"]) == 0
    assert "is complete" in capsys.readouterr().out
    assert (cut.stat().st_ino, cut.stat().st_mtime_ns) == (before.st_ino, before.st_mtime_ns)


def _chunk_span(path: Path, i: int) -> tuple[int, int]:
    with open(path, "rb") as fh:
        c = make_reader(fh).get_summary().chunk_indexes[i]
    return c.chunk_start_offset, c.chunk_length


def test_in_place_refuses_a_symlink(full, tmp_path, capsys):
    target = _cut(full, tmp_path / "target.mcap", 3000)
    link = tmp_path / "link.mcap"
    link.symlink_to(target)
    assert repair_main([str(link), "--in-place"]) == 2
    assert "symlink" in capsys.readouterr().err
    assert link.is_symlink() and target.read_bytes() == full.read_bytes()[:3000]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full.mcap", "link.mcap", "target.mcap"]


def test_in_place_refuses_a_file_damaged_before_its_end_but_o_writes_what_precedes(full, tmp_path, capsys):
    data = bytearray(full.read_bytes())
    start, length = _chunk_span(full, 5)
    data[start:start + length] = bytes(length)  # a chunk zeroed: unreadable bytes, then more chunks
    cut = tmp_path / "damaged.mcap"
    cut.write_bytes(bytes(data[:len(data) // 2 + start // 2]))
    before = cut.read_bytes()
    assert repair_main([str(cut), "--in-place"]) == 2
    assert "damaged before its end" in capsys.readouterr().err
    assert cut.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["damaged.mcap", "full.mcap"]
    assert repair_main([str(cut), "-o", str(tmp_path / "fixed.mcap")]) == 0
    assert f"damage: byte {start}: unreadable bytes" in capsys.readouterr().out
    got = _library_messages(tmp_path / "fixed.mcap")
    assert got == [m for m in _library_messages(full) if m[1] <= _chunk_end_time(full, 4)]


# ---------------------------------------------------------------------------------------------- refusals

def test_an_existing_output_is_refused_unless_overwrite_which_never_writes_through_a_link(full, tmp_path, capsys):
    cut = _cut(full, tmp_path / "cut.mcap", 3000)
    precious = tmp_path / "precious.mcap"
    precious.write_bytes(b"mine")
    out = tmp_path / "out.mcap"
    out.symlink_to(precious)
    assert repair_main([str(cut), "-o", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert out.is_symlink() and precious.read_bytes() == b"mine"
    assert repair_main([str(cut), "-o", str(out), "--overwrite"]) == 0
    assert not out.is_symlink() and precious.read_bytes() == b"mine"
    assert len(_library_messages(out)) > 0
    assert repair_main([str(cut), "-o", str(cut)]) == 2  # OUT is FILE: --in-place is the way to replace it
    assert cut.read_bytes() == full.read_bytes()[:3000]


def test_what_is_not_an_mcap_file_is_a_clear_error_with_exit_2(tmp_path, capsys):
    text = tmp_path / "notes.mcap"
    text.write_bytes(b"not an mcap at all" * 10)
    for argv, message in [([str(text), "-o", str(tmp_path / "o.mcap")], "not an MCAP file"),
                          ([str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "o.mcap")], "no file at"),
                          ([str(tmp_path), "-o", str(tmp_path / "o.mcap")], "is a directory")]:
        assert repair_main(argv) == 2, argv
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        repair_main([str(text)])  # neither -o nor --in-place
    assert exc.value.code == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.mcap"]


def test_a_complete_file_is_left_alone(full, tmp_path, capsys):
    assert repair_main([str(full), "-o", str(tmp_path / "o.mcap")]) == 0
    assert "is complete" in capsys.readouterr().out and not (tmp_path / "o.mcap").exists()


def test_a_file_cut_inside_its_header_gives_an_empty_complete_file(full, tmp_path, capsys):
    cut = _cut(full, tmp_path / "cut.mcap", 12)
    assert repair_main([str(cut), "-o", str(tmp_path / "o.mcap")]) == 0
    assert "0 messages recovered" in capsys.readouterr().out
    with open(tmp_path / "o.mcap", "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count == 0


# ------------------------------------------------------------------------------------------- interrupts

def test_sigterm_during_the_repair_leaves_the_input_untouched_and_no_temporary_file(full, tmp_path, monkeypatch,
                                                                                    capsys):
    cut = _cut(full, tmp_path / "cut.mcap", full.stat().st_size - 200)
    before = cut.read_bytes()
    written = []
    add_message = Writer.add_message

    def add_and_get_killed(self, *args, **kwargs):
        add_message(self, *args, **kwargs)
        written.append(1)
        if len(written) == 20:
            os.kill(os.getpid(), signal.SIGTERM)  # the handler main installs turns it into an orderly stop

    monkeypatch.setattr(Writer, "add_message", add_and_get_killed)
    previous = signal.getsignal(signal.SIGTERM)
    assert repair_main([str(cut), "--in-place"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is previous  # restored
    assert len(written) == 20 and cut.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "full.mcap"]


def test_a_failed_verification_moves_nothing_into_place(full, tmp_path, monkeypatch, capsys):
    cut = _cut(full, tmp_path / "cut.mcap", 3000)
    monkeypatch.setattr(repair_module, "make_reader", lambda fh, **kw: _NoSummary())
    assert repair_main([str(cut), "-o", str(tmp_path / "o.mcap")]) == 1
    assert "verification failed" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "full.mcap"]


class _NoSummary:
    """A reader that finds no summary (as make_reader would in a file the Writer failed to finish)."""

    def get_summary(self):
        return None

    def iter_messages(self, **kwargs):
        return iter(())


# ------------------------------------------------------------------------------------------ the hints

def test_the_reader_and_the_replay_summary_point_at_the_repair_tool(full, tmp_path):
    cut = _cut(full, tmp_path / "cut.mcap", full.stat().st_size // 2)
    with BagReader(cut) as reader:
        list(reader.raw_messages())
        assert any(f"riav-bag-repair {cut}" in p for p in reader.problems)
    summary = ReplaySummary(str(cut), "out.mcap", input_skipped={"truncated_chunk": 1})
    assert f"run riav-bag-repair {cut} to make it readable" in summary.format()
    assert "riav-bag-repair" not in ReplaySummary(str(cut), "out.mcap", input_skipped={"garbage_bytes": 9}).format()


def test_the_console_script_repairs_a_file(full, tmp_path):
    cut = _cut(full, tmp_path / "cut.mcap", 3000)
    done = subprocess.run([str(BIN / "riav-bag-repair"), str(cut), "-o", str(tmp_path / "o.mcap")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "messages recovered" in done.stdout and len(_library_messages(tmp_path / "o.mcap")) > 0
