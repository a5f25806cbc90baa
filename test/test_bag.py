"""riav_ros.bag: files that independent readers accept, bit-identical round trips, and damaged bags.

No DDS here: rclpy is only used for (de)serialisation, which needs no rclpy.init.
"""
from __future__ import annotations

import logging
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import ReliabilityPolicy, qos_profile_sensor_data
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField

from riav_ros.bag import (BagReader, BagWriter, message_definition, normalize_type_name, playback_qos,
                          type_hash)

REPO = Path(__file__).resolve().parents[1]
H, W, N = 24, 32, 6          # small frames, a few of them: the point is the format, not the volume
T0 = 1_700_000_000_000_000_000
DT = 50_000_000


def _stamp(msg, t_ns: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
    msg.header.frame_id = "camera_optical"


def _frames(i: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    cloud = np.zeros(50, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    for name in ("x", "y", "z"):
        cloud[name] = rng.normal(size=50).astype(np.float32)
    cloud["rgb"] = rng.integers(0, 1 << 24, 50, dtype=np.uint32)
    return {"rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            "depth": rng.uniform(0.1, 20.0, (H, W)).astype(np.float32), "cloud": cloud}


def _messages(n: int = N) -> list[tuple[str, object, int]]:
    """(topic, message, log time): Image rgb8 + 32FC1, CameraInfo, PoseStamped, PointCloud2 per frame.

    Header stamps are the frame time; log times add the topic's index (ns), so every message has its own.
    """
    out = []
    for i in range(n):
        t = T0 + i * DT
        f = _frames(i)
        rgb = Image(height=H, width=W, encoding="rgb8", step=W * 3)
        rgb.data = f["rgb"].tobytes()
        depth = Image(height=H, width=W, encoding="32FC1", step=W * 4)
        depth.data = f["depth"].tobytes()
        info = CameraInfo(height=H, width=W, distortion_model="plumb_bob")
        info.k = [100.0 + i, 0.0, W / 2, 0.0, 100.0, H / 2, 0.0, 0.0, 1.0]
        pose = PoseStamped()
        pose.pose.position.x, pose.pose.orientation.w = 0.1 * i, 1.0
        cloud = PointCloud2(height=1, width=50, point_step=16, row_step=800, is_dense=True)
        cloud.fields = [PointField(name=c, offset=4 * k, datatype=PointField.FLOAT32 if c != "rgb" else
                                   PointField.UINT32, count=1) for k, c in enumerate(("x", "y", "z", "rgb"))]
        cloud.data = f["cloud"].tobytes()
        for k, (topic, msg) in enumerate((("/cam/image_raw", rgb), ("/cam/depth", depth),
                                          ("/cam/camera_info", info), ("/cam/pose", pose), ("/cam/points", cloud))):
            _stamp(msg, t)
            out.append((topic, msg, t + k))
    return out


def _write(path: Path, compression: str = "zstd", chunk_size: int = 16 << 10, n: int = N, **kw) -> BagWriter:
    with BagWriter(path, compression=compression, chunk_size=chunk_size, **kw) as w:
        w.add_topic("/cam/image_raw", "sensor_msgs/msg/Image", qos=qos_profile_sensor_data)
        for topic, msg, t in _messages(n):
            w.write(topic, msg, t)
    return w


def _check_arrays(i: int, rgb: bytes, depth: bytes, cloud: bytes) -> None:
    f = _frames(i)
    np.testing.assert_array_equal(np.frombuffer(rgb, np.uint8).reshape(H, W, 3), f["rgb"])
    np.testing.assert_array_equal(np.frombuffer(depth, np.float32).reshape(H, W), f["depth"])
    np.testing.assert_array_equal(np.frombuffer(cloud, f["cloud"].dtype), f["cloud"])


def _index(msg) -> int:
    return (msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec - T0) // DT


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
@pytest.mark.parametrize("bare", [True, False], ids=["bare", "dir"])
def test_roundtrip_with_independent_readers(tmp_path: Path, bare: bool, compression: str) -> None:
    out = tmp_path / ("b.mcap" if bare else "b")
    w = _write(out, compression)
    mcap_file = w.mcap_path
    assert (out / "metadata.yaml").is_file() != bare and mcap_file.is_file()

    # ours
    with BagReader(out) as r:
        assert r.used_index and not r.skipped
        got = list(r.messages())
        assert [(m.topic, m.log_time_ns) for m in got] == [(t, ts) for t, _, ts in _messages()]
        by_topic = {}
        for m in got:
            by_topic.setdefault(_index(m.msg), {})[m.topic] = m.msg
        for i, d in by_topic.items():
            _check_arrays(i, d["/cam/image_raw"].data, d["/cam/depth"].data, d["/cam/points"].data)
            assert d["/cam/camera_info"].k[0] == 100.0 + i and d["/cam/pose"].pose.position.x == 0.1 * i

    # rosbags, no default typestore: the types come from our schema text
    from rosbags.highlevel import AnyReader
    with AnyReader([out]) as ar:
        assert {c.topic: c.msgtype for c in ar.connections} == {t: normalize_type_name(type(m))
                                                               for t, m, _ in _messages(1)}
        seen = {}
        for conn, ts, raw in ar.messages():
            m = ar.deserialize(raw, conn.msgtype)
            seen.setdefault(_index(m), {})[conn.topic] = m
            if conn.topic == "/cam/image_raw":
                assert conn.ext.offered_qos_profiles[0].reliability.name == "BEST_EFFORT"
        assert len(seen) == N
        for i, d in seen.items():
            _check_arrays(i, d["/cam/image_raw"].data.tobytes(), d["/cam/depth"].data.tobytes(),
                          d["/cam/points"].data.tobytes())
            assert [f.name for f in d["/cam/points"].fields] == ["x", "y", "z", "rgb"]
            assert d["/cam/camera_info"].k[0] == 100.0 + i

    # mcap + mcap_ros2 (its own .msg parser over our schema text)
    with open(mcap_file, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary.statistics.message_count == 5 * N and len(summary.chunk_indexes) > 1
        assert {c.compression for c in summary.chunk_indexes} == {"" if compression == "none" else compression}
        assert reader.get_header().profile == "ros2"
        assert "rosbag2" in {m.name for m in reader.iter_metadata()}
        decoded = {}
        for schema, channel, message, m in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert channel.metadata["topic_type_hash"] == type_hash(schema.name)
            decoded.setdefault(_index(m), {})[channel.topic] = m
        for i, d in decoded.items():
            _check_arrays(i, bytes(d["/cam/image_raw"].data), bytes(d["/cam/depth"].data),
                          bytes(d["/cam/points"].data))
            assert d["/cam/camera_info"].header.frame_id == "camera_optical"


def test_schema_text_is_built_like_rosbag2() -> None:
    share = Path(__import__("sysconfig").get_path("data")) / "share"
    assert message_definition("std_msgs/msg/String") == (share / "std_msgs/msg/String.msg").read_text()
    text = message_definition("sensor_msgs/PointCloud2")
    parts = text.split("\n" + "=" * 80 + "\nMSG: ")
    assert parts[0] == (share / "sensor_msgs/msg/PointCloud2.msg").read_text()
    # dependencies depth-first in sorted order, each once, named as written in the .msg files
    assert [p.split("\n", 1)[0] for p in parts[1:]] == ["sensor_msgs/PointField", "std_msgs/Header",
                                                        "builtin_interfaces/Time"]
    assert type_hash("sensor_msgs/msg/Image").startswith("RIHS01_d31d41a9")


def test_topics_qos_and_filters(tmp_path: Path) -> None:
    _write(tmp_path / "b.mcap")
    with BagReader(tmp_path / "b.mcap") as r:
        info = r.topics
        assert {t: (i.type, i.count) for t, i in info.items()} == {
            "/cam/image_raw": ("sensor_msgs/msg/Image", N), "/cam/depth": ("sensor_msgs/msg/Image", N),
            "/cam/camera_info": ("sensor_msgs/msg/CameraInfo", N), "/cam/pose": ("geometry_msgs/msg/PoseStamped", N),
            "/cam/points": ("sensor_msgs/msg/PointCloud2", N)}
        assert info["/cam/image_raw"].qos[0]["reliability"] == "best_effort"
        assert playback_qos(info["/cam/image_raw"].qos).reliability == ReliabilityPolicy.BEST_EFFORT
        assert playback_qos(info["/cam/depth"].qos).reliability == ReliabilityPolicy.RELIABLE
        assert r.time_range_ns == (T0, T0 + (N - 1) * DT + 4) and r.message_count == 5 * N
        window = list(r.messages(topics=["/cam/depth", "/cam/pose"], start_ns=T0 + DT, end_ns=T0 + 3 * DT))
        assert [(m.topic, m.log_time_ns - T0) for m in window] == [
            ("/cam/depth", DT + 1), ("/cam/pose", DT + 3), ("/cam/depth", 2 * DT + 1), ("/cam/pose", 2 * DT + 3)]
        raw = next(r.raw_messages(topics=["/cam/depth"]))  # the recorded CDR (its padding bytes are arbitrary)
        assert deserialize_message(raw.data, Image).data == _messages(1)[1][1].data


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    _write(tmp_path / "b.mcap")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        BagWriter(tmp_path / "b.mcap")
    _write(tmp_path / "b.mcap", n=2, overwrite=True)
    assert BagReader(tmp_path / "b.mcap").message_count == 10

    _write(tmp_path / "d")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        BagWriter(tmp_path / "d")
    _write(tmp_path / "d", n=1, overwrite=True)
    assert BagReader(tmp_path / "d").message_count == 5
    (tmp_path / "d" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not deleting"):
        BagWriter(tmp_path / "d", overwrite=True)
    (tmp_path / "empty").mkdir()
    BagWriter(tmp_path / "empty").close()  # an existing empty directory is fine


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_file_is_finished_when_the_block_raises(tmp_path: Path, exc: type[BaseException]) -> None:
    with pytest.raises(exc):
        with BagWriter(tmp_path / "b") as w:
            for topic, msg, t in _messages(3):
                w.write(topic, msg, t)
            raise exc()
    w.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        w.write("/cam/pose", PoseStamped(), T0)
    r = BagReader(tmp_path / "b")
    assert r.used_index and r.message_count == 15 and (tmp_path / "b" / "metadata.yaml").is_file()


def test_unfinished_file_from_a_killed_writer_is_read_by_linear_scan(tmp_path: Path) -> None:
    w = BagWriter(tmp_path / "b", chunk_size=4 << 10)
    for topic, msg, t in _messages():
        w.write(topic, msg, t)
    w._file.flush()  # what is on disk when the recorder dies now: chunks so far, no summary, no metadata.yaml
    r = BagReader(tmp_path / "b")
    got = list(r.messages())
    assert not r.used_index and 0 < len(got) < 5 * N and r.problems
    assert [m.log_time_ns for m in got] == [t for _, _, t in _messages()][:len(got)]
    w.close()
    assert BagReader(tmp_path / "b").message_count == 5 * N


def test_open_writer_is_finished_at_interpreter_exit(tmp_path: Path) -> None:
    """A program that never closes its writer (here: raw CDR bytes, as a raw subscription records them)."""
    script = (
        "import sys\n"
        "from rclpy.serialization import serialize_message\n"
        "from sensor_msgs.msg import Image\n"
        "from riav_ros.bag import BagWriter\n"
        "w = BagWriter(sys.argv[1])\n"
        "w.add_topic('/raw', 'sensor_msgs/Image')\n"
        "for i in range(3):\n"
        "    w.write('/raw', serialize_message(Image(width=i)), 1000 + i)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    subprocess.run([sys.executable, "-c", script, str(tmp_path / "b")], env=env, check=True, timeout=60)
    r = BagReader(tmp_path / "b")
    assert r.used_index and (tmp_path / "b" / "metadata.yaml").is_file()
    assert [(m.topic, m.log_time_ns, m.msg.width) for m in r.messages()] == [("/raw", 1000 + i, i) for i in range(3)]


def _raw(path: Path) -> list[tuple[str, int, bytes]]:
    with BagReader(path) as r:
        return [(m.topic, m.log_time_ns, m.data) for m in r.raw_messages()]


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_truncated_file_yields_the_readable_prefix(tmp_path: Path, compression: str) -> None:
    src = tmp_path / "full.mcap"
    _write(src, compression)
    full, ref = src.read_bytes(), _raw(src)
    with open(src, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    mid = chunks[1].chunk_start_offset + int(chunks[1].chunk_length * 0.7)
    before = sum(1 for m in ref if m[1] <= chunks[0].message_end_time)  # messages in complete chunks
    cuts = [5, 8, 20, chunks[0].chunk_start_offset + 30, mid] + [int(len(full) * f) for f in (0.5, 0.9)] + [
        chunks[-1].chunk_start_offset + chunks[-1].chunk_length, len(full) - 30, len(full) - 1]
    cut_file = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_file.write_bytes(full[:cut])
        with BagReader(cut_file) as r:
            got = [(m.topic, m.log_time_ns, m.data) for m in r.raw_messages()]
            assert got == ref[:len(got)], cut
            assert len(list(r.messages())) == len(got) and not r.used_index and r.problems
            if cut == mid:
                assert r.skipped["truncated_chunk"] == 1
                # an uncompressed chunk is salvaged up to its last complete message
                assert len(got) > before if compression == "none" else len(got) >= before
            if cut >= chunks[-1].chunk_start_offset + chunks[-1].chunk_length:
                assert len(got) == len(ref)  # only (part of) the summary is missing


def test_a_record_is_read_within_its_own_length() -> None:
    """A damaged length inside a record raises Corrupt; it never reads on into the record that follows."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Channel, Message

    from riav_ros.bag.mcap_records import Corrupt, read_record

    rb = RecordBuilder()
    Channel(id=3, topic="/a", message_encoding="cdr", metadata={"k": "v"}, schema_id=1).write(rb)
    Message(channel_id=3, sequence=0, log_time=7, publish_time=7, data=b"\x01\x02").write(rb)
    data = bytearray(rb.end())
    channel_len = 9 + 2 + 2 + (4 + 2) + (4 + 3) + 4 + (4 + 1 + 4 + 1)
    op, channel, end = read_record(bytes(data), 0, len(data))
    assert (op, end, channel.topic, channel.metadata) == (0x04, channel_len, "/a", {"k": "v"})
    op, message, end = read_record(bytes(data), channel_len, len(data))
    assert (op, end, message.log_time, message.data) == (0x05, len(data), 7, b"\x01\x02")
    struct.pack_into("<I", data, channel_len - 14, 40)  # the metadata map's byte length, now past the record
    with pytest.raises(Corrupt):
        read_record(bytes(data), 0, len(data))
    with pytest.raises(Corrupt):  # a record longer than what holds it
        read_record(bytes(data), channel_len, len(data) - 1)


@pytest.mark.parametrize("how", ["overwrite", "insert"])
def test_garbage_in_the_middle_skips_only_the_damage(tmp_path: Path, how: str, caplog) -> None:
    src = tmp_path / "full.mcap"
    _write(src, "zstd", n=12)
    full, ref = src.read_bytes(), _raw(src)
    with open(src, "rb") as fh:
        chunk = make_reader(fh).get_summary().chunk_indexes[2]
    k = chunk.chunk_start_offset + chunk.chunk_length // 2
    junk = np.random.default_rng(7).integers(0, 256, 300, dtype=np.uint8).tobytes()
    bad = full[:k] + junk + full[k + 300:] if how == "overwrite" else full[:k] + junk + full[k:]
    (tmp_path / "bad.mcap").write_bytes(bad)
    with caplog.at_level(logging.WARNING, logger="riav_ros.bag"):
        r = BagReader(tmp_path / "bad.mcap")
        got = [(m.topic, m.log_time_ns, m.data) for m in r.raw_messages()]
    lost = [m for m in ref if chunk.message_start_time <= m[1] <= chunk.message_end_time]
    assert got == [m for m in ref if m not in lost]  # everything else, in order, including what follows
    assert r.skipped["corrupt_chunk"] == 1 and "corrupt" in caplog.text
    if how == "overwrite":   # the summary still holds: the index finds the other chunks and counts the loss
        assert r.used_index and r.skipped["lost_messages"] == len(lost)
    else:                    # offsets shifted: linear scan, resynchronised on the next chunk
        assert not r.used_index and r.skipped["garbage_bytes"] > 0


def test_unknown_types_channels_and_bad_cdr_are_skipped(tmp_path: Path, caplog) -> None:
    path = tmp_path / "mixed.mcap"
    img = _messages(1)[0][1]
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE)
        w.start(profile="ros2", library="test")
        good = w.register_schema("sensor_msgs/msg/Image", "ros2msg",
                                 message_definition("sensor_msgs/msg/Image").encode())
        alien = w.register_schema("alien_msgs/msg/Saucer", "ros2msg", b"float64 speed\n")  # only the bag has it
        ghost = w.register_schema("ghost_msgs/msg/Nothing", "ros2msg", b"")  # no definition anywhere
        c_img = w.register_channel("/img", "cdr", good)
        c_alien = w.register_channel("/alien", "cdr", alien)
        c_json = w.register_channel("/json", "json", good)
        c_ghost = w.register_channel("/ghost", "cdr", ghost)
        saucer = b"\x00\x01\x00\x00" + struct.pack("<d", 2.5)
        for i, (cid, data) in enumerate([(c_img, serialize_message(img)), (c_alien, saucer),
                                         (c_img, b"\x00\x01\x00\x00junk"), (c_json, b"{}"), (99, b"x"),
                                         (c_img, serialize_message(img)), (c_ghost, bytes(8))]):
            w.add_message(channel_id=cid, log_time=T0 + i, publish_time=T0 + i, data=data)
        w.finish()
    with caplog.at_level(logging.WARNING, logger="riav_ros.bag"):
        r = BagReader(path)
        assert [m.topic for m in r.raw_messages()] == ["/img", "/alien", "/img", "/img", "/ghost"]
        assert r.skipped == {"unsupported_encoding": 1, "unknown_channel": 1}
        got = list(r.messages())
    # a type with no installed class is decoded from the bag's schema; one without a definition is skipped
    assert [(m.topic, m.log_time_ns) for m in got] == [("/img", T0), ("/alien", T0 + 1), ("/img", T0 + 5)]
    assert got[1].msg.speed == 2.5
    assert r.skipped == {"unsupported_encoding": 1, "unknown_channel": 1, "unknown_type": 1, "deserialize_error": 1}
    assert "ghost_msgs/msg/Nothing" in caplog.text and "does not deserialize" in caplog.text


def test_unchunked_file_and_directory_without_metadata(tmp_path: Path) -> None:
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("geometry_msgs/msg/PoseStamped", "ros2msg",
                                message_definition("geometry_msgs/msg/PoseStamped").encode())
        cid = w.register_channel("/pose", "cdr", sid)
        for t in (T0 + 2, T0, T0 + 1):  # out of order on disk: the reader yields log-time order
            w.add_message(channel_id=cid, log_time=t, publish_time=t, data=serialize_message(PoseStamped()))
        w.finish()
    r = BagReader(path)
    assert [m.log_time_ns for m in r.messages()] == [T0, T0 + 1, T0 + 2] and not r.problems

    _write(tmp_path / "d", n=2)
    (tmp_path / "d" / "metadata.yaml").unlink()
    assert BagReader(tmp_path / "d").message_count == 10


def test_rejects_what_is_not_a_bag(tmp_path: Path) -> None:
    from riav_ros.bag import BagError
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match="not an MCAP"):
        BagReader(tmp_path / "x.mcap")
    with pytest.raises(BagError, match="no bag"):
        BagReader(tmp_path / "missing")
    with pytest.raises(TypeError, match="PoseStamped"):
        with BagWriter(tmp_path / "w.mcap") as w:
            w.add_topic("/img", Image)
            w.write("/img", PoseStamped(), T0)
    with pytest.raises(LookupError, match="no definition"), BagWriter(tmp_path / "w2.mcap") as w:
        w.add_topic("/x", "alien_msgs/msg/Saucer")
