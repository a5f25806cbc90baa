"""Fault injection for riav-replay: nothing a user recorded is lost or overwritten.

``--overwrite`` never deletes the input or other recordings; a replay killed with SIGKILL keeps every
prediction it had made; metrics and previews are never written through existing files or links; a bag
whose first chunk is damaged is salvaged with its summary's definitions (also when the summary fails its
CRC), and one of which nothing can be read is an error. Expected counts come from the mcap library reading the undamaged original.
"""
from __future__ import annotations

import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import yaml
from geometry_msgs.msg import PoseStamped
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from riav_ros.bag import BagReader, BagWriter
from riav_ros.tools.demo import DEMO_TOPICS, make_demo_bag
from riav_ros.tools.replay import main as replay_main

BIN = Path(sys.executable).parent
FRAMES, WIDTH, HEIGHT, FPS = 10, 96, 64, 3.0
CHUNK_SIZE = 32 << 10  # several chunks per bag, as in any long recording
HEADER_END = 45  # magic (8) + the Header record of a riav_ros.bag file (9 + 8 + 20): the first chunk's offset

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory) -> Path:
    return make_demo_bag(tmp_path_factory.mktemp("faults") / "in.mcap", frames=FRAMES, width=WIDTH, height=HEIGHT,
                         fps=FPS, chunk_size=CHUNK_SIZE).path


def _args(checkpoint: Path, *args: object, gru_iters: int = 2, quiet: bool = True) -> list[str]:
    return [*map(str, args), *(["-q"] if quiet else []), "--threads", "1", "-p", f"checkpoint:={checkpoint}",
            "-p", f"inference_width:={WIDTH}", "-p", f"inference_height:={HEIGHT}", "-p", f"gru_iters:={gru_iters}"]


def _tree(root: Path) -> dict[str, bytes | str]:
    """Every entry under ``root``: a file's bytes, a symlink's target (links are not followed), 'dir'."""
    out: dict[str, bytes | str] = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            path = Path(folder) / name
            key = str(path.relative_to(root))
            out[key] = ("-> " + os.readlink(path) if path.is_symlink() else
                        "dir" if path.is_dir() else path.read_bytes())
    return out


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


# ---------------------------------------------------------------------------------------- --overwrite

def test_overwrite_never_touches_the_input_or_what_lies_beside_it(demo_bag, tmp_path, tiny_checkpoint, capsys):
    recs, bagdir = tmp_path / "recs", tmp_path / "bagdir"
    recs.mkdir()
    bagdir.mkdir()
    shutil.copy(demo_bag, recs / "in.mcap")
    shutil.copy(demo_bag, recs / "other.mcap")
    shutil.copy(demo_bag, bagdir / "bagdir_0.mcap")  # a bag directory (read without metadata.yaml)
    (tmp_path / "alias.mcap").symlink_to(recs / "in.mcap")
    (tmp_path / "alias_dir").symlink_to(recs)
    before = _tree(tmp_path)
    cases = [(recs / "in.mcap", recs),                  # OUTPUT contains the input (and another recording)
             (bagdir, bagdir / "bagdir_0.mcap"),        # OUTPUT is the input's own file
             (bagdir, bagdir / "run"),                  # a new bag inside the input directory
             (recs / "in.mcap", tmp_path / "alias.mcap"),  # a symlink to the input
             (recs / "in.mcap", tmp_path / "alias_dir")]   # a symlink to the directory holding the input
    for source, output in cases:
        assert replay_main(_args(tiny_checkpoint, source, "-o", output, "--overwrite")) == 1, (source, output)
        assert "must not be the INPUT" in capsys.readouterr().err
    assert _tree(tmp_path) == before


def test_overwrite_replaces_only_the_files_the_run_writes(demo_bag, tmp_path, tiny_checkpoint, capsys):
    out = tmp_path / "run"
    assert replay_main(_args(tiny_checkpoint, demo_bag, "-o", out, "--max-frames", 3)) == 0
    capsys.readouterr()
    first = _tree(out)
    assert sorted(first) == ["metadata.yaml", "run_0.mcap"]
    shutil.copy(demo_bag, out / "other.mcap")  # somebody's recording in the same directory
    assert replay_main(_args(tiny_checkpoint, demo_bag, "-o", out, "--overwrite")) == 1
    assert "other.mcap" in capsys.readouterr().err
    assert _tree(out) == {**first, "other.mcap": demo_bag.read_bytes()}

    (out / "other.mcap").unlink()
    assert replay_main(_args(tiny_checkpoint, demo_bag, "-o", out, "--overwrite", "--max-frames", 6)) == 0
    predictions = int(re.search(r"predictions (\d+)", capsys.readouterr().out).group(1))
    assert sorted(os.listdir(out)) == ["metadata.yaml", "run_0.mcap"] and _tree(out) != first
    with BagReader(out) as reader:
        assert reader.used_index and reader.topics["/depth/image"].count == predictions > 0


# ----------------------------------------------------------------------------------------------- kill -9

def _stream_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time, CDR) of what the mcap library's streaming reader gets from a file that may end mid-record."""
    topics: dict[int, str] = {}
    out: list[tuple[str, int, bytes]] = []
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    out.append((topics[record.channel_id], record.log_time, record.data))
        except McapError:  # the end of an unfinished file: a record cut short, no footer
            pass
    return out


def test_the_writer_puts_each_flushed_chunk_on_disk_before_it_is_closed(tmp_path):
    out = tmp_path / "open.mcap"
    writer = BagWriter(out, chunk_size=64 << 20, flush_period_s=0.0)  # a chunk never fills; time closes it
    try:
        on_disk = []
        for i in range(3):
            writer.write("/pose", PoseStamped(), 1000 + i)
            on_disk.append(len(_stream_messages(out)))
        writer.flush()
        on_disk.append(len(_stream_messages(out)))
    finally:
        writer.close()
    # the first message opens a chunk; the next write finds it flush_period_s old and closes it; flush() too
    assert on_disk == [0, 2, 2, 3]
    assert [t for _, t, _ in _stream_messages(out)] == [1000, 1001, 1002]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_replay_killed_with_sigkill_keeps_every_prediction_it_reported(tmp_path, tiny_checkpoint):
    bag = make_demo_bag(tmp_path / "long.mcap", frames=120, width=WIDTH, height=HEIGHT, fps=FPS,
                        chunk_size=CHUNK_SIZE).path
    with BagReader(bag) as reader:
        image_stamps = [_stamp_ns(m.msg) for m in reader.messages(topics=[DEMO_TOPICS.image])]
    out = tmp_path / "killed.mcap"
    cmd = [str(BIN / "riav-replay"), *_args(tiny_checkpoint, bag, "-o", out, gru_iters=12, quiet=False)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env=os.environ.copy())
    try:
        reported = 0
        while reported < 2:  # progress lines (one every 5 s off a TTY) count the predictions made so far
            line = proc.stderr.readline()
            assert line and "100.0%" not in line, "riav-replay finished before it could be killed"
            found = re.search(r"\| predictions (\d+) ", line)
            reported = int(found.group(1)) if found else reported
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == -signal.SIGKILL

    by_mcap = [deserialize_message(data, Image) for topic, _, data in _stream_messages(out) if topic == "/depth/image"]
    assert len(by_mcap) >= reported
    with BagReader(out) as reader:
        ours = [m.msg for m in reader.messages(topics=["/depth/image"])]
        assert not reader.used_index  # no summary: the file was never finished
    assert len(ours) >= len(by_mcap)  # BagReader also salvages a chunk cut short
    stamps = [_stamp_ns(m) for m in ours]
    assert stamps[:len(by_mcap)] == [_stamp_ns(m) for m in by_mcap]
    assert stamps == sorted(set(stamps)) and set(stamps) <= set(image_stamps)
    assert all(m.encoding == "32FC1" and len(m.data) == m.height * m.step > 0 for m in ours)


# ------------------------------------------------------------------------------------ metrics and previews

def test_metrics_and_previews_are_never_written_through_existing_files_or_links(demo_bag, tmp_path, tiny_checkpoint,
                                                                              capsys):
    victim, elsewhere, out = tmp_path / "victim.txt", tmp_path / "elsewhere", tmp_path / "run.mcap"
    victim.write_bytes(b"precious")
    elsewhere.mkdir()
    scored = ["--gt-depth", DEMO_TOPICS.gt_depth, "--max-frames", 4]
    refusals = [("run_metrics.json", lambda p: p.write_bytes(b"mine")),
                ("run_metrics.csv", lambda p: p.symlink_to(tmp_path / "missing.csv")),  # a dangling link
                ("run_previews", lambda p: p.symlink_to(elsewhere))]
    for name, make in refusals:
        make(tmp_path / name)
        assert replay_main(_args(tiny_checkpoint, demo_bag, "-o", out, *scored)) == 1, name
        assert "already exists" in capsys.readouterr().err
        assert not os.path.lexists(out) and not (tmp_path / "missing.csv").exists()  # refused before writing
        (tmp_path / name).unlink()

    (tmp_path / "run_metrics.json").symlink_to(victim)
    os.link(victim, tmp_path / "run_metrics.csv")  # the same file under two names
    (tmp_path / "run_previews").symlink_to(elsewhere)
    assert replay_main(_args(tiny_checkpoint, demo_bag, "-o", out, *scored, "--overwrite")) == 0
    assert victim.read_bytes() == b"precious" and os.listdir(elsewhere) == []
    assert not any(p.is_symlink() for p in tmp_path.iterdir() if p.name.startswith("run_"))
    report = json.loads((tmp_path / "run_metrics.json").read_text())
    assert report["scored"] >= 1
    rows = (tmp_path / "run_metrics.csv").read_text().splitlines()
    assert rows[0].startswith("row,stamp,status") and len(rows) == report["predictions"] + 2
    assert report["previews"] and sorted(report["previews"]) == sorted(os.listdir(tmp_path / "run_previews"))
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]

    # a rerun replaces the previews it wrote before (others' files stay), so no stale preview is left behind
    stale = tmp_path / "run_previews" / "2_last_1.000000000.png"
    stale.write_bytes(b"an earlier run's preview")
    (tmp_path / "run_previews" / "notes.txt").write_text("mine")
    assert replay_main(_args(tiny_checkpoint, demo_bag, "-o", out, *scored, "--overwrite")) == 0
    assert sorted(os.listdir(tmp_path / "run_previews")) == sorted(report["previews"] + ["notes.txt"])


# ------------------------------------------------------------------------------------------------ salvage

def _chunks(path: Path) -> list[tuple[int, int, Counter[str]]]:
    """(offset, length, messages per topic) of every chunk, read with the mcap library through the summary."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        topics = {c.id: c.topic for c in summary.channels.values()}
        out = []
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            fh.seek(index.chunk_start_offset)
            chunk = next(iter(StreamReader(fh, skip_magic=True, emit_chunks=True).records))
            counts = Counter(topics[r.channel_id] for r in breakup_chunk(chunk) if isinstance(r, Message))
            out.append((index.chunk_start_offset, index.chunk_length, counts))
    return out


def test_a_damaged_first_chunk_is_salvaged_with_the_schemas_and_channels_of_the_summary(demo_bag, tmp_path,
                                                                                      tiny_checkpoint, capsys):
    damaged = tmp_path / "damaged.mcap"
    shutil.copy(demo_bag, damaged)
    zeroed = range(HEADER_END, HEADER_END + 4096)
    with open(damaged, "r+b") as fh:
        fh.seek(zeroed.start)
        fh.write(bytes(len(zeroed)))
    chunks = _chunks(demo_bag)
    assert chunks[0][0] == zeroed.start  # the damage hits the first chunk, which holds every definition
    intact = sum((counts for offset, length, counts in chunks
                  if offset >= zeroed.stop or offset + length <= zeroed.start), Counter())
    lost = sum((counts for *_, counts in chunks), Counter()).total() - intact.total()
    assert intact.total() > 0 and lost > 0

    with BagReader(damaged) as reader:
        assert Counter(m.topic for m in reader.messages()) == intact
        assert reader.skipped["garbage_bytes"] > 0
        assert (reader.skipped["corrupt_chunk"], reader.skipped["lost_messages"]) == (1, lost)  # from its index
    out = tmp_path / "out.mcap"
    assert replay_main(_args(tiny_checkpoint, damaged, "-o", out)) == 0
    text = capsys.readouterr().out
    assert f"frames {intact[DEMO_TOPICS.image]} |" in text and "garbage_bytes" in text
    predictions = int(re.search(r"predictions (\d+)", text).group(1))
    with BagReader(out) as reader:
        assert reader.topics["/depth/image"].count == predictions > 0


def test_a_summary_failing_its_crc_still_defines_the_channels_of_a_damaged_first_chunk(demo_bag, tmp_path):
    data = bytearray(demo_bag.read_bytes())
    data[HEADER_END:HEADER_END + 4096] = bytes(4096)  # the first chunk, which holds every definition
    data[-8 - 4] ^= 0xFF  # the footer's summary CRC (just before the closing magic): the summary is distrusted
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    intact = sum((counts for offset, _, counts in _chunks(demo_bag)[1:]), Counter())
    assert intact.total() > 0

    with BagReader(damaged) as reader:
        assert Counter(m.topic for m in reader.messages()) == intact
        assert not reader.used_index and "summary CRC mismatch" in reader.problems[0]
        assert reader.skipped["garbage_bytes"] > 0 and reader.skipped["unknown_channel"] == 0
        assert {t: info.count for t, info in reader.topics.items() if info.count} == dict(intact)


def test_a_bag_of_which_nothing_can_be_read_is_an_error(demo_bag, tmp_path, tiny_checkpoint, capsys):
    every_chunk = tmp_path / "every_chunk.mcap"  # every chunk's data garbled, the summary intact
    data = bytearray(demo_bag.read_bytes())
    for offset, length, _ in _chunks(demo_bag):
        middle = offset + length // 2
        data[middle:middle + 64] = b"\xa5" * 64
    every_chunk.write_bytes(bytes(data))
    nothing_after_the_header = tmp_path / "zeros.mcap"
    nothing_after_the_header.write_bytes(demo_bag.read_bytes()[:HEADER_END] + bytes(64 << 10))
    for bag in (every_chunk, nothing_after_the_header):
        assert replay_main(_args(tiny_checkpoint, bag, "-o", tmp_path / f"{bag.stem}_out.mcap")) == 1, bag
        err = capsys.readouterr().err
        assert f"nothing in {bag} could be read" in err, err


# ------------------------------------------------------------------------------------- OUTPUT cannot be written

def _file_size_limit(limit: int):
    """preexec_fn: files the process writes may not grow past ``limit`` bytes (RLIMIT_FSIZE). With SIGXFSZ
    ignored, the write that would pass it fails with EFBIG ("File too large"), as a full disk fails with ENOSPC."""
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


_OUTPUT_TYPES = {"/depth/image": Image, "/depth/camera_info": CameraInfo, "/points": PointCloud2}


def _mcap_messages(path: Path) -> list[tuple[str, int, object]]:
    """(topic, log time, message) of every message, read by the mcap library's ordinary (seeking) reader.

    Messages, not CDR bytes: rclpy's serializer leaves the alignment padding uninitialised."""
    with open(path, "rb") as fh:
        return [(channel.topic, message.log_time, deserialize_message(message.data, _OUTPUT_TYPES[channel.topic]))
                for _, channel, message in make_reader(fh).iter_messages(log_time_order=False)]


@pytest.mark.parametrize("case", ["flush after a prediction", "chunk filled inside the pipeline's sink"])
def test_an_output_that_cannot_be_written_ends_the_replay_with_exit_1_and_keeps_what_came_before(
        case, demo_bag, tmp_path, tiny_checkpoint):
    """The write that passes the limit is the chunk flushed after a prediction (small outputs), or, with a point
    cloud bigger than BagWriter's 4 MiB chunk (640x480 at the camera's resolution), the chunk the mcap writer
    closes while the pipeline writes the outputs. Either way: exit 1 with one line saying why, and OUTPUT ends
    after its last whole chunk, holding exactly the first messages of a run that could write everything."""
    extra: list[str] = []
    bag, limit = demo_bag, None
    if case.startswith("chunk"):
        bag = make_demo_bag(tmp_path / "vga.mcap", frames=6, width=640, height=480, fps=FPS).path
        extra, limit = ["-p", "output_resolution:=camera"], 6_000_000
    full = tmp_path / "full.mcap"
    assert replay_main(_args(tiny_checkpoint, bag, "-o", full, *extra)) == 0
    everything = _mcap_messages(full)
    depths = [m for m in everything if m[0] == "/depth/image"]
    assert len(depths) >= 2
    limit = limit or full.stat().st_size // 2

    out = tmp_path / "limited.mcap"
    proc = subprocess.run([str(BIN / "riav-replay"), *_args(tiny_checkpoint, bag, "-o", out, *extra)],
                          preexec_fn=_file_size_limit(limit), capture_output=True, text=True, timeout=120,
                          env=os.environ.copy())
    assert proc.returncode == 1, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"riav-replay: could not write {out}: File too large; replay stopped after "), last
    assert "Traceback" not in proc.stderr
    if case.startswith("chunk"):
        assert "could not publish the outputs" in proc.stderr   # the pipeline counted it; the replay stopped

    kept = _mcap_messages(out)                                   # a finished file: no error from the reader
    kept_depths = [m for m in kept if m[0] == "/depth/image"]
    assert 0 < len(kept_depths) < len(depths)
    assert kept == everything[:len(kept)]                        # the same messages, in the same order
    assert f"OUTPUT closed holding the first {len(kept_depths)} of them ({len(kept)} messages)" in last
    assert out.stat().st_size <= limit
    with BagReader(out) as reader:
        assert [m.topic for m in reader.messages()] == [m[0] for m in kept] and not reader.skipped


_WRITE_UNTIL_IT_FAILS = """
import sys
from geometry_msgs.msg import PoseStamped
from riav_ros.bag import BagWriteError, BagWriter
writer = BagWriter(sys.argv[1], compression="none")
written = 0
try:
    for i in range(100_000):
        msg = PoseStamped()
        msg.pose.position.x = float(i)
        writer.write("/pose", msg, 1_000 + i)
        writer.flush()                                  # one chunk per message
        written += 1
except BagWriteError as err:
    print(written, err, flush=True)
try:
    writer.close()
except BagWriteError as err:
    print("close:", err.kept_messages)
"""


def test_a_bag_directory_whose_file_cannot_grow_is_closed_after_its_last_whole_chunk(tmp_path):
    out = tmp_path / "bag"
    proc = subprocess.run([sys.executable, "-c", _WRITE_UNTIL_IT_FAILS, str(out)], capture_output=True, text=True,
                          preexec_fn=_file_size_limit(20_000), timeout=60, env=os.environ.copy())
    assert proc.returncode == 0, proc.stderr[-2000:]
    first, closing = proc.stdout.strip().splitlines()
    written = int(first.split()[0])
    assert written > 10 and first.endswith(f"could not write {out / 'bag_0.mcap'}: File too large")
    assert closing == f"close: {written}"                  # every flushed message kept, the failed one not
    with open(out / "bag_0.mcap", "rb") as fh:
        xs = [deserialize_message(m.data, PoseStamped).pose.position.x for _, _, m in make_reader(fh).iter_messages()]
    assert xs == [float(i) for i in range(written)]
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == written
    assert meta["topics_with_message_count"][0]["message_count"] == written
