"""Bags built to hurt the reader: decompression bombs, schema amplification, endless names, misleading paths.

Every bag is written here, byte by byte (MCAP records) or by rosbags (sqlite3), and in each a good message
after the hostile part must still be read. Memory is checked with tracemalloc: zstd's and lz4's output are
Python bytes, so a reader that inflates a bomb shows it in the peak.
"""
from __future__ import annotations

import functools
import logging
import shutil
import sqlite3
import sys
import tracemalloc
from pathlib import Path

import pytest
import yaml
import zstandard
from mcap.records import Channel, Schema
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Writer
from rosbags.typesys import Stores, get_typestore

from riav_ros.bag import BagError, BagLimits, BagReader, BagReaderBase, open_bag
from riav_ros.bag.limits import MIB

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # the MCAP generators of the benchmark
from mcap_records import STRING, zstd_bomb  # noqa: E402
from mcap_records import cdr_string as _cdr, mcap_chunk as _chunk, mcap_end as _end, mcap_head as _head  # noqa: E402
from mcap_records import mcap_messages as _records, string_channel as _string_channel  # noqa: E402

TF = "tf2_msgs/msg/TFMessage"  # decoded from the bag's own schema (see _schema_decoding_for_tf)
BOMB = 64 * MIB                # what a bomb inflates to; the budget in these tests is 1 MiB
SMALL = BagLimits(max_decompressed_bytes=1 * MIB)
SEP = "\n" + "=" * 80 + "\n"
_zstd_bomb = functools.partial(zstd_bomb, BOMB)


@pytest.fixture(autouse=True)
def _schema_decoding_for_tf(monkeypatch):
    """The reader decodes TF from the bag's own schema, as where tf2_msgs is not installed: these bags test that
    decoder's bounds (where tf2_msgs is installed, its rclpy class would refuse them before any bound applies)."""
    import riav_ros.bag.reader_base as bag_reader
    installed = bag_reader.message_class
    monkeypatch.setattr(bag_reader, "message_class", lambda name: None if name == TF else installed(name))


def _read(path: Path, limits: BagLimits | None = None) -> tuple[BagReaderBase, list[tuple[str, int, object]], int]:
    """(reader, decoded messages as (topic, log time, message), tracemalloc peak in bytes while reading)."""
    tracemalloc.start()
    try:
        reader = open_bag(path, limits=limits)
        got = [(m.topic, m.log_time_ns, m.msg) for m in reader.messages()]
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    reader.close()
    return reader, got, peak


def _texts(got: list[tuple[str, int, object]]) -> list[tuple[int, str]]:
    return [(t, msg.data) for _, t, msg in got]


# -- decompression bombs (MCAP) ------------------------------------------------------------------------


def _bag_ending_in_a_cut_chunk(tmp_path: Path, chunk: bytes) -> Path:
    """A bag of two files: "before" at 10 then ``chunk`` cut short by the end of the first, "after" at 30 in the
    second."""
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag_0.mcap").write_bytes(_head(*_string_channel()) + _chunk(_records((1, 10, _cdr("before"))), 10)
                                     + chunk[:len(chunk) - 64])
    (bag / "bag_1.mcap").write_bytes(_head(*_string_channel()) + _chunk(_records((1, 30, _cdr("after"))), 30) + _end())
    return bag


def test_a_cut_off_chunk_never_inflates_past_its_header_size(tmp_path: Path) -> None:
    """A chunk cut by the end of the file, claiming 8 KB, whose zstd stream inflates to 64 MiB: decompression
    stops at 8 KB + 1 byte and the chunk is refused; the next file of the bag is read."""
    bomb = _zstd_bomb(prefix=_records((1, 20, _cdr("inside the bomb"))))
    bag = _bag_ending_in_a_cut_chunk(tmp_path, _chunk(b"", 20, "zstd", bomb, claimed=8192))
    reader, got, peak = _read(bag, SMALL)
    assert _texts(got) == [(10, "before"), (30, "after")]
    assert reader.skipped["truncated_chunk"] == 1
    assert any("inflates past the 8192 bytes it claims" in p for p in reader.problems)
    assert peak < 8 * MIB  # inflating the whole readable part of the cut chunk would take about 64 MiB


def test_a_cut_off_chunk_claiming_more_than_the_budget_is_refused_unread(tmp_path: Path) -> None:
    bag = _bag_ending_in_a_cut_chunk(tmp_path, _chunk(b"", 20, "zstd", _zstd_bomb(), claimed=BOMB))
    reader, got, peak = _read(bag, SMALL)
    assert _texts(got) == [(10, "before"), (30, "after")]
    assert reader.skipped["decompression_limit"] == 1
    offset = len(_head(*_string_channel())) + len(_chunk(_records((1, 10, _cdr("before"))), 10))
    (problem,) = [p for p in reader.problems if "budget" in p]
    assert f"chunk at byte {offset} refused" in problem
    assert f"claims {BOMB} bytes uncompressed" in problem and f"budget of {MIB} bytes" in problem
    assert peak < 8 * MIB


@pytest.mark.parametrize("content_size", [True, False], ids=["frame-states-size", "streamed"])
def test_a_whole_chunk_bomb_is_refused_and_the_next_chunk_read(tmp_path: Path, content_size: bool) -> None:
    """A complete chunk honestly claiming 64 MiB (a zstd frame that states its size, or not): refused over the
    1 MiB budget before anything is decompressed; the chunk after it is read."""
    path = tmp_path / "whole.mcap"
    bomb = _chunk(b"", 20, "zstd", _zstd_bomb(content_size=content_size), claimed=BOMB)
    path.write_bytes(_head(*_string_channel()) + _chunk(_records((1, 10, _cdr("before"))), 10) + bomb
                     + _chunk(_records((1, 30, _cdr("after"))), 30) + _end())
    reader, got, peak = _read(path, SMALL)
    assert _texts(got) == [(10, "before"), (30, "after")]
    assert reader.skipped["decompression_limit"] == 1 and reader.skipped["corrupt_chunk"] == 0
    assert peak < 8 * MIB


def test_a_chunk_that_lies_about_its_size_never_inflates_beyond_the_claim(tmp_path: Path) -> None:
    """A complete chunk claiming 8 KB whose zstd frame states 64 MiB: the library would allocate what the
    frame states; the reader stops at the claim and drops the chunk as corrupt."""
    path = tmp_path / "liar.mcap"
    bomb = _chunk(b"", 20, "zstd", _zstd_bomb(content_size=True), claimed=8192)
    path.write_bytes(_head(*_string_channel()) + bomb + _chunk(_records((1, 30, _cdr("after"))), 30) + _end())
    reader, got, peak = _read(path, SMALL)
    assert _texts(got) == [(30, "after")]
    assert reader.skipped["corrupt_chunk"] == 1
    assert peak < 8 * MIB


def test_the_budget_lets_a_chunk_within_it_through(tmp_path: Path) -> None:
    """The bound is not a ban: a 3 MB zstd chunk reads under the default budget and is refused under 1 MiB."""
    records = _records(*[(1, 10 + i, _cdr("x" * 1000)) for i in range(3000)])
    path = tmp_path / "big.mcap"
    path.write_bytes(_head(*_string_channel()) + _chunk(records, 10, "zstd", zstandard.compress(records),
                                                        claimed=len(records)) + _end())
    assert len(records) > 2 * MIB
    assert len(list(BagReader(path).raw_messages())) == 3000
    small = BagReader(path, limits=SMALL)
    assert list(small.raw_messages()) == [] and small.skipped["decompression_limit"] == 1


def test_limits_are_validated() -> None:
    for bad in (0, -1, 1.5, True, "512"):
        with pytest.raises(ValueError, match="positive integer"):
            BagLimits(max_decompressed_bytes=bad)


# -- decompression bombs (sqlite3, rosbags' zstd compression) ------------------------------------------


def _rosbags_bag(path: Path, texts: list[str], mode: CompressionMode | None = None) -> None:
    store = get_typestore(Stores.ROS2_JAZZY)
    writer = Writer(path, version=9)
    if mode is not None:
        writer.set_compression(mode, CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection("/good", STRING, typestore=store)
        for i, text in enumerate(texts):
            writer.write(conn, 10 * (i + 1), store.serialize_cdr(store.types[STRING](data=text), STRING))


def test_a_message_compressed_db3_bomb_is_refused_and_the_next_message_read(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    _rosbags_bag(bag, ["before", "placeholder", "after"], CompressionMode.MESSAGE)
    (db,) = bag.glob("*.db3")
    with sqlite3.connect(db) as con:
        con.execute("UPDATE messages SET data = ? WHERE timestamp = 20", (_zstd_bomb(),))
    reader, got, peak = _read(bag, SMALL)
    assert _texts(got) == [(10, "before"), (30, "after")]
    assert reader.skipped["decompression_limit"] == 1 and reader.skipped["corrupt_storage"] == 0
    (problem,) = [p for p in reader.problems if "budget" in p]
    assert "at 20 ns refused: it decompresses to more than the budget of 1048576 bytes" in problem
    assert peak < 8 * MIB


def test_a_file_compressed_db3_bomb_is_refused_before_rosbags_unpacks_it(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    _rosbags_bag(bag, ["before", "after"], CompressionMode.FILE)
    reader, got, _ = _read(bag)  # the real file-compressed bag reads
    assert _texts(got) == [(10, "before"), (20, "after")]
    (packed,) = bag.glob("*.zstd")
    packed.write_bytes(_zstd_bomb(prefix=zstandard.ZstdDecompressor().stream_reader(packed.read_bytes()).read()))
    tracemalloc.start()
    try:
        with pytest.raises(BagError, match=r"zstd file compression\) refused: it decompresses to more than the "
                                           r"budget of 1048576 bytes"):
            open_bag(bag, limits=SMALL)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * MIB


# -- schema amplification ------------------------------------------------------------------------------


def _amplifying_bag(path: Path, schema_text: str) -> None:
    """A 4-byte TFMessage (the CDR header alone) under ``schema_text``, then a good String message."""
    path.write_bytes(_head(Schema(id=2, name=TF, encoding="ros2msg", data=schema_text.encode()),
                           Channel(id=2, topic="/tf", message_encoding="cdr", schema_id=2, metadata={}),
                           *_string_channel())
                     + _chunk(_records((2, 10, b"\x00\x01\x00\x00"), (1, 20, _cdr("after"))), 10) + _end())


def test_the_nested_array_schema_of_the_issue_is_bounded(tmp_path: Path) -> None:
    """B[300] -> C[300] -> uint8[0]: 90,000 structs from 4 bytes. Refused under a 100,000-object bound (the
    bound counts every struct, list and array: 180,602); decoded under the default of 1,000,000."""
    text = f"B[300] b{SEP}MSG: tf2_msgs/B\nC[300] c{SEP}MSG: tf2_msgs/C\nuint8[0] x\n"
    path = tmp_path / "tf.mcap"
    _amplifying_bag(path, text)
    reader, got, _ = _read(path, BagLimits(max_decoded_objects=100_000))
    assert [(topic, t) for topic, t, _ in got] == [("/good", 20)]
    assert reader.skipped["object_limit"] == 1
    (problem,) = [p for p in reader.problems if "objects" in p]
    assert "up to 180602 objects, over the limit of 100000 (max_decoded_objects)" in problem
    with BagReader(path) as reader:  # not traced: tracemalloc slows the 180,602 allocations tenfold
        got = [(m.topic, m.log_time_ns, m.msg) for m in reader.messages()]
    assert [(topic, t) for topic, t, _ in got] == [("/tf", 10), ("/good", 20)]
    assert len(got[0][2].b) == 300 and len(got[0][2].b[0].c) == 300


def test_a_deeper_nesting_is_refused_under_the_default_bound(tmp_path: Path) -> None:
    """B[200] -> C[200] -> D[200] -> uint8[0]: 8 million structs from 4 bytes, refused without decoding."""
    text = (f"B[200] b{SEP}MSG: tf2_msgs/B\nC[200] c{SEP}MSG: tf2_msgs/C\nD[200] d{SEP}"
            f"MSG: tf2_msgs/D\nuint8[0] x\n")
    path = tmp_path / "tf.mcap"
    _amplifying_bag(path, text)
    reader, got, peak = _read(path)
    assert [(topic, t) for topic, t, _ in got] == [("/good", 20)]
    assert reader.skipped["object_limit"] == 1
    assert peak < 32 * MIB  # 8 million dataclass instances would take gigabytes


def test_a_sequence_of_empty_structs_is_refused(tmp_path: Path) -> None:
    """E[] of F[] of an empty struct: each count is checked only against the bytes left, which empty elements
    never use, so 40 KB could make 10^8 objects; such a schema is refused for every message."""
    text = f"E[] e{SEP}MSG: tf2_msgs/E\nF[] f{SEP}MSG: tf2_msgs/F\nuint8[0] x\n"
    path = tmp_path / "tf.mcap"
    _amplifying_bag(path, text)
    reader, got, _ = _read(path)
    assert [(topic, t) for topic, t, _ in got] == [("/good", 20)]
    assert reader.skipped["object_limit"] == 1
    assert any("a type that takes no bytes" in p for p in reader.problems)


def test_real_tf_messages_stay_far_below_the_bound(tmp_path: Path) -> None:
    """A 1000-transform TFMessage decoded from rosbags' built-in schema: bound and decode both fine."""
    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=2)
    transform = T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="map"), child_frame_id="base",
        transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=1.0, y=2.0, z=3.0),
                                                   rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0,
                                                                                               w=1.0)))
    data = store.serialize_cdr(T[TF](transforms=[transform] * 1000), TF)
    path = tmp_path / "tf.mcap"
    path.write_bytes(_head(Schema(id=2, name=TF, encoding="ros2msg", data=b""),
                           Channel(id=2, topic="/tf", message_encoding="cdr", schema_id=2, metadata={}))
                     + _chunk(_records((2, 10, bytes(data))), 10) + _end())
    reader, got, _ = _read(path, BagLimits(max_decoded_objects=50_000))  # it makes 17,002 objects (bound: 20,780)
    assert reader.skipped["object_limit"] == 0
    assert len(got[0][2].transforms) == 1000 and got[0][2].transforms[999].transform.translation.z == 3.0


# -- unbounded names in messages -----------------------------------------------------------------------


def test_ten_kilobyte_names_are_clipped_in_problems_and_logs(tmp_path: Path, caplog) -> None:
    long_topic, long_type = "/" + "t" * 10_000, "pkg/msg/" + "T" * 10_000
    path = tmp_path / "names.mcap"
    path.write_bytes(_head(*_string_channel(),
                           Channel(id=2, topic=long_topic, message_encoding="cdr", schema_id=1, metadata={}),
                           Schema(id=3, name=long_type, encoding="ros2msg", data=b""),
                           Channel(id=3, topic=long_topic + "/b", message_encoding="cdr", schema_id=3, metadata={}),
                           Channel(id=4, topic=long_topic + "/c", message_encoding="cdr", schema_id=99, metadata={}),
                           Channel(id=5, topic=long_topic + "/d", message_encoding="x" * 10_000, schema_id=1,
                                   metadata={}))
                     + _chunk(_records((2, 10, b"\x00\x01\x00\x00" + b"\xff" * 10_000), (3, 11, b"\x00\x01\x00\x00"),
                                       (4, 12, b""), (5, 13, b""), (1, 20, _cdr("after"))), 10) + _end())
    with caplog.at_level(logging.WARNING, logger="riav_ros.bag"):
        reader, got, _ = _read(path)
    assert _texts(got) == [(20, "after")]
    assert {k: reader.skipped[k] for k in ("deserialize_error", "unknown_type", "unknown_schema",
                                           "unsupported_encoding")} == dict.fromkeys(
        ("deserialize_error", "unknown_type", "unknown_schema", "unsupported_encoding"), 1)
    assert len(reader.problems) == 5  # and "no footer record"
    assert max(len(p) for p in reader.problems) < 400 + len(str(path))
    assert max(len(r.getMessage()) for r in caplog.records) < 400 + len(str(path))


# -- paths that SQLite's file: URI misreads ------------------------------------------------------------


@pytest.mark.parametrize(("name", "decoy"), [("a?b.db3", "a"), ("a#b.db3", "a"), ("a%62.db3", "ab.db3")])
def test_sqlite_uri_characters_in_a_path_are_refused(tmp_path: Path, name: str, decoy: str) -> None:
    """``file:a?b.db3?immutable=1`` opens the file ``a``; ``%62`` is 'b'. Such a path is refused by name, never
    read as the decoy; the same bag under a clean name reads."""
    _rosbags_bag(tmp_path / "right", ["right"])
    _rosbags_bag(tmp_path / "wrong", ["wrong"])
    shutil.copy(next((tmp_path / "right").glob("*.db3")), tmp_path / name)
    shutil.copy(next((tmp_path / "wrong").glob("*.db3")), tmp_path / decoy)
    bad = name[1]
    with pytest.raises(BagError, match=rf"its path contains \{bad}" if bad != "%" else "its path contains %"):
        open_bag(tmp_path / name)
    shutil.copy(tmp_path / name, tmp_path / "clean.db3")
    assert _texts(_read(tmp_path / "clean.db3")[1]) == [(10, "right")]


def test_a_bag_directory_listing_such_a_file_is_refused(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    _rosbags_bag(bag, ["right"])
    (db,) = bag.glob("*.db3")
    db.rename(bag / "x#y.db3")
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["relative_file_paths"] = ["x#y.db3"]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(BagError, match="its path contains #"):
        open_bag(bag)


# -- the budget on riav-replay's command line ----------------------------------------------------------


def test_riav_replay_passes_its_budget_flag_to_the_reader(tmp_path: Path, monkeypatch) -> None:
    from riav_ros.tools import replay as replay_module

    seen: dict[str, object] = {}

    def fake_replay(input, output, **kwargs):
        seen.update(kwargs)
        raise replay_module.ReplayError("stop here")

    monkeypatch.setattr(replay_module, "replay", fake_replay)
    assert replay_module.main([str(tmp_path / "in"), "-o", str(tmp_path / "out.mcap"), "--max-decompressed-mib", "3",
                               "-q"]) == 1
    assert seen["bag_limits"] == BagLimits(max_decompressed_bytes=3 * MIB)
    with pytest.raises(SystemExit):
        replay_module.main([str(tmp_path / "in"), "-o", str(tmp_path / "out.mcap"), "--max-decompressed-mib", "0"])
