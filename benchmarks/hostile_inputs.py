"""What each hostile input costs: peak memory and outcome of the project's own entry points, one process per case.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/hostile_inputs.py              # every case, a Markdown table
    .venv/bin/python benchmarks/hostile_inputs.py --only png_ihdr_60000,tf_cycle   # some of them
    .venv/bin/python benchmarks/hostile_inputs.py --case tf_cycle                  # one case: one JSON line

Each case runs in a fresh interpreter (``--case NAME``), so its peak RSS is its own: it imports what it needs,
builds its hostile input in a temporary directory with the generators below and in mcap_records.py (streamed:
a 256 MiB bomb is never held whole), notes ``ru_maxrss`` (the baseline: imports and building, before the input
reaches the project's code), feeds it to the entry point the node or the command line tools use, and prints
{"case", "input_size", "outcome", "peak_rss_mib", "baseline_rss_mib", "seconds"}: ``seconds`` is the time of
feeding the input, ``outcome`` the drop reason, the exception class with its short text, or the exit code. The
parent prints the table (added = peak - baseline) under the provenance line of benchmarks/stamp.py. A case
whose process dies is a row too, with its exit status.

Bag cases read with the default ``BagLimits`` (512 MiB decompression budget), as riav-replay does without
``--max-decompressed-mib``; one case repeats the whole-chunk bomb under a 64 MiB budget to show what the flag
buys.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mcap_records import (MIB, STRING, cdr_string, mcap_chunk, mcap_end, mcap_head, mcap_messages,  # noqa: E402
                          string_channel, zstd_bomb)

BOMB_BYTES = 256 * MIB          # what the decompression bombs inflate to
OUTCOME_SHOWN = 200             # characters of an outcome text kept in the JSON line and the table
CASE_TIMEOUT_S = 300
SEP = "\n" + "=" * 80 + "\n"    # separates the definitions of a ros2msg schema text
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NESTED_TYPE = "bench_msgs/msg/Nest"  # a type no package installs: decoded from the schema the bag carries
START_NS = 1_700_000_000 * 10**9


def peak_rss_mib() -> float:
    """The process's peak resident set so far (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def short(text: str, limit: int = OUTCOME_SHOWN) -> str:
    """One line of at most ``limit`` characters (outcomes quote error texts, which are already bounded)."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


class Probe:
    """The instant a case has its imports and its input ready: the baseline RSS is noted and the clock starts."""

    def __init__(self) -> None:
        self.baseline_mib: float | None = None
        self.started: float | None = None

    def feeding(self) -> None:
        self.baseline_mib = peak_rss_mib()
        self.started = time.perf_counter()


@dataclass(frozen=True)
class Result:
    input_size: str                              # bytes, or transforms for the TF cases
    outcome: str


def size_text(n: int) -> str:
    if n < 10_000:
        return f"{n} B"
    return f"{n / 1000:.0f} KB" if n < 10_000_000 else f"{n / 1e6:.0f} MB"


@dataclass(frozen=True)
class Case:
    name: str
    what: str                                    # the input, as the table names it
    run: Callable[[Path, Probe], Result]


# -- generators: images ----------------------------------------------------------------------------------------


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png_claiming(width: int, height: int, bit_depth: int = 8) -> bytes:
    """A greyscale PNG whose IHDR declares width x height, with one empty IDAT: 69 bytes whatever the size."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return PNG_SIGNATURE + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", zlib.compress(b"")) + png_chunk(b"IEND", b"")


def black_png(side: int) -> bytes:
    """A real, complete 8-bit greyscale PNG of side x side black pixels, compressed row by row (never held whole)."""
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    compressor = zlib.compressobj(9)
    row = bytes(1 + side)  # filter byte 0, then the pixels
    idat = b"".join(compressor.compress(row) for _ in range(side)) + compressor.flush()
    return PNG_SIGNATURE + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


def jpeg_claiming(width: int, height: int) -> bytes:
    """An 8x8 JPEG from OpenCV whose baseline frame header (SOF0) is patched to declare width x height."""
    import cv2
    import numpy as np

    data = bytearray(cv2.imencode(".jpg", np.full((8, 8, 3), 90, np.uint8))[1].tobytes())
    sof = data.index(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, height, width)
    return bytes(data)


def compressed_image(fmt: str, payload: bytes) -> Any:
    from sensor_msgs.msg import CompressedImage

    msg = CompressedImage(format=fmt)
    msg.header.stamp.sec = 7
    msg.data = payload
    return msg


def synchroniser_outcome(msg: Any, max_image_pixels: int = 0) -> str:
    """Feed one image to the node's FrameSynchronizer (no camera_info yet): the drop it reports, or that it waits."""
    from riav_ros.inputs.sync import FrameSynchronizer

    drops: list[tuple[str, str]] = []
    sync = FrameSynchronizer(max_image_pixels=max_image_pixels, on_drop=lambda reason, detail: drops.append(
        (reason, detail)))
    sync.add_image(msg)
    if drops:
        return "; ".join(f"drop {reason}: {detail}" for reason, detail in drops)
    return f"decoded, waiting for its pose (pending {sync.pending_count})"


def _image_case(build: Callable[[], Any], max_image_pixels: int = 0) -> Callable[[Path, Probe], Result]:
    def run(tmp: Path, probe: Probe) -> Result:
        import riav_ros.inputs.sync  # noqa: F401 - the synchroniser and its decoders, imported before the baseline

        msg = build()
        probe.feeding()
        return Result(size_text(len(msg.data)), synchroniser_outcome(msg, max_image_pixels))
    return run


def _other_format(ext: str) -> Callable[[], Any]:
    def build() -> Any:
        import cv2
        import numpy as np

        image = np.random.default_rng(1).integers(0, 256, (512, 512, 3), dtype=np.uint8)
        return compressed_image("jpeg", cv2.imencode(ext, image)[1].tobytes())
    return build


def case_compressed_depth_bomb(tmp: Path, probe: Probe) -> Result:
    """A compressedDepth ground-truth image: the 12-byte header, then a 16-bit PNG claiming 60000x60000."""
    from riav_ros.messages.conversions import ConversionError
    from riav_ros.tools.evaluate import ground_truth_metres

    msg = compressed_image("16UC1; compressedDepth png", struct.pack("<iff", 0, 0.5, -1.0)
                           + png_claiming(60000, 60000, bit_depth=16))
    probe.feeding()
    try:
        depth = ground_truth_metres(msg)
    except ConversionError as err:
        return Result(size_text(len(msg.data)), f"{err.reason}: {err.detail}")
    return Result(size_text(len(msg.data)), f"decoded to {depth.shape}")


# -- generators: MCAP files written record by record -----------------------------------------------------------


def lz4_bomb(size: int = BOMB_BYTES) -> bytes:
    """``size`` 0xFF bytes as one lz4 frame (about 1 MB: lz4 compresses at most about 255:1)."""
    import lz4.frame

    compressor = lz4.frame.LZ4FrameCompressor()
    block = b"\xff" * MIB
    parts = [compressor.begin()] + [compressor.compress(block) for _ in range(size // MIB)] + [compressor.flush()]
    return b"".join(parts)


def read_bag(path: Path, limits: Any = None) -> str:
    """Every message of the bag through its reader (open_bag): what was delivered and what was skipped, by reason."""
    from riav_ros.bag import open_bag

    with open_bag(path, limits=limits) as reader:
        delivered = [m.topic for m in reader.messages()]
        skipped = {k: v for k, v in sorted(reader.skipped.items()) if v}
    text = ", ".join(f"{k} {v}" for k, v in skipped.items()) or "nothing"
    return f"read {len(delivered)} messages ({', '.join(sorted(set(delivered))) or 'none'}); skipped {text}"


def _bag_case(build: Callable[[Path], Path], budget_mib: int | None = None) -> Callable[[Path, Probe], Result]:
    def run(tmp: Path, probe: Probe) -> Result:
        from riav_ros.bag import BagLimits

        path = build(tmp)
        size = sum(p.stat().st_size for p in ([path] if path.is_file() else path.rglob("*")) if p.is_file())
        limits = BagLimits(max_decompressed_bytes=budget_mib * MIB) if budget_mib else None
        probe.feeding()
        return Result(size_text(size), read_bag(path, limits))
    return run


def build_cut_chunk(tmp: Path) -> Path:
    """Bag of two files: the first ends inside a zstd chunk claiming 8 KB whose stream inflates to 256 MiB."""
    bag = tmp / "bag"
    bag.mkdir()
    bomb = mcap_chunk(b"", 20, "zstd", zstd_bomb(BOMB_BYTES, prefix=mcap_messages((1, 20, cdr_string("inside")))),
                      claimed=8192)
    (bag / "bag_0.mcap").write_bytes(mcap_head(*string_channel()) + mcap_chunk(mcap_messages(
        (1, 10, cdr_string("before"))), 10) + bomb[:len(bomb) - 64])
    (bag / "bag_1.mcap").write_bytes(mcap_head(*string_channel()) + mcap_chunk(mcap_messages(
        (1, 30, cdr_string("after"))), 30) + mcap_end())
    return bag


def _build_whole_chunk(tmp: Path, compression: str, compressed: bytes, claimed: int) -> Path:
    """A good chunk, the bomb chunk, a good chunk."""
    path = tmp / "bomb.mcap"
    path.write_bytes(mcap_head(*string_channel()) + mcap_chunk(mcap_messages((1, 10, cdr_string("before"))), 10)
                     + mcap_chunk(b"", 20, compression, compressed, claimed=claimed)
                     + mcap_chunk(mcap_messages((1, 30, cdr_string("after"))), 30) + mcap_end())
    return path


def build_zstd_whole_chunk(tmp: Path) -> Path:
    """A complete zstd chunk that honestly claims the 256 MiB its frame inflates to."""
    return _build_whole_chunk(tmp, "zstd", zstd_bomb(BOMB_BYTES, content_size=True), BOMB_BYTES)


def build_lz4_liar(tmp: Path) -> Path:
    """A complete lz4 chunk claiming 8 KB whose frame inflates to 256 MiB."""
    return _build_whole_chunk(tmp, "lz4", lz4_bomb(), 8192)


def build_db3_bomb(tmp: Path) -> Path:
    """A rosbags sqlite3 bag compressed per message, the middle message replaced by the 256 MiB zstd bomb."""
    import sqlite3

    from rosbags.rosbag2 import CompressionFormat, CompressionMode, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    bag = tmp / "bag"
    writer = Writer(bag, version=9)
    writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection("/good", STRING, typestore=store)
        for i, text in enumerate(("before", "placeholder", "after")):
            writer.write(conn, 10 * (i + 1), store.serialize_cdr(store.types[STRING](data=text), STRING))
    (db,) = bag.glob("*.db3")
    with sqlite3.connect(db) as con:
        con.execute("UPDATE messages SET data = ? WHERE timestamp = 20", (zstd_bomb(BOMB_BYTES),))
    con.close()
    return bag


def _schema_bag(text: str) -> Callable[[Path], Path]:
    """A bag whose NESTED_TYPE schema is ``text``; one 4-byte message of it (the CDR header alone), then a String."""
    def build(tmp: Path) -> Path:
        from mcap.records import Channel, Schema

        path = tmp / "schema.mcap"
        path.write_bytes(mcap_head(Schema(id=2, name=NESTED_TYPE, encoding="ros2msg", data=text.encode()),
                                   Channel(id=2, topic="/nest", message_encoding="cdr", schema_id=2, metadata={}),
                                   *string_channel())
                         + mcap_chunk(mcap_messages((2, 10, b"\x00\x01\x00\x00"), (1, 20, cdr_string("after"))), 10)
                         + mcap_end())
        return path
    return build


def case_long_topic(tmp: Path, probe: Probe) -> Result:
    """A 10 KB topic name on a channel whose message does not deserialize: the problem text stays short."""
    from mcap.records import Channel

    from riav_ros.bag import BagReader

    path = tmp / "names.mcap"
    long_topic = "/" + "t" * 10_000
    path.write_bytes(mcap_head(*string_channel(), Channel(id=2, topic=long_topic, message_encoding="cdr", schema_id=1,
                                                          metadata={}))
                     + mcap_chunk(mcap_messages((2, 10, b"\x00\x01\x00\x00" + b"\xff" * 64),
                                                (1, 20, cdr_string("after"))), 10) + mcap_end())
    probe.feeding()
    with BagReader(path) as reader:
        delivered = [m.topic for m in reader.messages()]
        longest = max(len(p) - len(str(path)) for p in reader.problems)
        skipped = {k: v for k, v in reader.skipped.items() if v}
    return Result(size_text(path.stat().st_size), f"read {len(delivered)} ({', '.join(delivered)}); skipped "
                  f"{skipped}; longest problem text {longest} characters besides the path")


def case_sqlite_question_mark(tmp: Path, probe: Probe) -> Result:
    """``a?b.db3`` beside a decoy ``a``: SQLite's file: URI would open the decoy."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from riav_ros.bag import BagError, open_bag

    store = get_typestore(Stores.ROS2_JAZZY)
    for name, text in (("right", "right"), ("decoy", "decoy")):
        with Writer(tmp / name, version=9) as writer:
            conn = writer.add_connection("/good", STRING, typestore=store)
            writer.write(conn, 10, store.serialize_cdr(store.types[STRING](data=text), STRING))
    shutil.copy(next((tmp / "right").glob("*.db3")), tmp / "a?b.db3")
    shutil.copy(next((tmp / "decoy").glob("*.db3")), tmp / "a")
    probe.feeding()
    try:
        with open_bag(tmp / "a?b.db3") as reader:
            texts = [m.msg.data for m in reader.messages()]
    except BagError as err:
        return Result(size_text((tmp / "a?b.db3").stat().st_size), f"BagError: {err}")
    return Result(size_text((tmp / "a?b.db3").stat().st_size), f"read {texts}")


# -- TF -------------------------------------------------------------------------------------------------------


def _shifted(x: float) -> Any:
    import numpy as np

    T = np.eye(4)
    T[0, 3] = x
    return T


def case_tf_cycle(tmp: Path, probe: Probe) -> Result:
    """map -> odom -> camera, then camera -> map: the transform that closes the loop."""
    from riav_ros.inputs.tf_tree import TransformRefusedError, TransformTree

    tree = TransformTree()
    tree.add("map", "odom", _shifted(1.0), 1.0)
    tree.add("odom", "camera", _shifted(0.5), 1.0)
    probe.feeding()
    try:
        tree.add("camera", "map", _shifted(-1.5), 1.0)
    except TransformRefusedError as err:
        camera_x = tree.lookup("map", "camera", 1.0)[0, 3]
        return Result("3 transforms", f"TransformRefusedError {err.reason}: {err.detail}; map->camera still "
                      f"{camera_x:g} m")
    return Result("3 transforms", "accepted")


def case_tf_chain(tmp: Path, probe: Probe) -> Result:
    """A chain f0 -> f1 -> ... -> f8000 added root first, then a lookup from the leaf to the root."""
    from riav_ros.inputs.tf_tree import TransformLookupError, TransformRefusedError, TransformTree

    tree = TransformTree()
    T = _shifted(1.0)
    probe.feeding()
    for k in range(1, 8001):
        try:
            tree.add(f"f{k - 1}", f"f{k}", T, 1.0)
        except TransformRefusedError:
            pass
    try:
        tree.lookup("f0", "f8000", 1.0)
        lookup = "lookup f0<-f8000 answered"
    except TransformLookupError as err:
        lookup = f"lookup f0<-f8000: {err.reason}"
    return Result("8000 transforms", f"refused {dict(tree.refused)} of 8000 (every link that would be the 1001st "
                                     f"below a root); {lookup}")


def _tf_out_of_order(window: float) -> Callable[[Path, Probe], Result]:
    """200,000 stamps 1 ms apart on a map -> odom -> base chain (odom -> base stamped), shuffled within each
    second (1000 stamps), added one by one; then lookups across the last seconds."""
    def run(tmp: Path, probe: Probe) -> Result:
        import numpy as np

        from riav_ros.inputs.tf_tree import TransformRefusedError, TransformTree

        n = 200_000
        order = np.arange(n).reshape(-1, 1000)
        order = np.random.default_rng(5).permuted(order, axis=1).ravel()
        tree = TransformTree(buffer_duration=window)
        tree.add("map", "odom", np.eye(4), static=True)
        probe.feeding()
        refused = 0
        for i in order:
            try:
                tree.add("odom", "base", _shifted(i * 1e-3), float(i) * 1e-3)
            except TransformRefusedError:
                refused += 1
        x = tree.lookup("map", "base", 199.9985, max_gap=0.01)[0, 3]
        return Result(f"{n} transforms", f"accepted {n - refused}, refused {refused}; {tree.stored} stamped "
                      f"transforms held; lookup at 199.9985 s: x = {x:.4f} m")
    return run


# -- fine-tuning, repair, ONNX cache, whole-bag replay -----------------------------------------------------------


class _TouchesWhenUnpickled:
    """Unpickling it calls Path.touch(marker): a side effect that shows whether planted code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        import pathlib

        return pathlib.Path.touch, (pathlib.Path(self.marker),)


def tiny_checkpoint(path: Path) -> Path:
    """A randomly initialised base-variant model (seed 0) in the project's checkpoint format."""
    import torch

    import riav_core

    torch.manual_seed(0)
    riav_core.save_checkpoint(riav_core.build_model("base"), path)
    return path


def case_planted_last_pt(tmp: Path, probe: Probe) -> Result:
    """riav-finetune with a work directory whose last.pt is a torch save holding a pickle that touches a marker."""
    import contextlib
    import io

    import torch

    from riav_core.train.trainer import TRAIN_STATE_FORMAT
    from riav_ros.tools import finetune
    from riav_ros.tools.demo import make_demo_bag

    marker = tmp / "MARKER"
    torch.save({"format": TRAIN_STATE_FORMAT, "step": 7, "note": _TouchesWhenUnpickled(marker)}, tmp / "probe.pt")
    with contextlib.suppress(Exception):
        torch.load(tmp / "probe.pt", weights_only=False)  # the unsafe way: the payload is live
    live = marker.exists()
    marker.unlink(missing_ok=True)
    bag = make_demo_bag(tmp / "tiny.mcap", frames=12, width=96, height=64, fps=15.0).path
    checkpoint = tiny_checkpoint(tmp / "tiny.pt")
    (tmp / "out.run").mkdir()
    shutil.copyfile(tmp / "probe.pt", tmp / "out.run" / "last.pt")
    probe.feeding()
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = finetune.main([str(bag), "-o", str(tmp / "out.pt"), "--checkpoint", str(checkpoint), "--size", "96x64",
                              "--steps", "1", "--train-iters", "1", "--threads", "1", "-q"])
    first = next((line for line in err.getvalue().splitlines() if line.strip()), "")
    return Result(size_text((tmp / "out.run" / "last.pt").stat().st_size),
                  f"exit {code}; marker {'created' if marker.exists() else 'absent'} (unsafe load creates it: "
                  f"{live}); {first}")


def case_cut_mcap_repair(tmp: Path, probe: Probe) -> Result:
    """A recording cut at 60 % of its bytes (what kill -9 leaves), riav-bag-repair, then mcap's strict reader."""
    import contextlib
    import io

    from mcap.reader import make_reader
    from sensor_msgs.msg import Image

    from riav_ros.bag import BagWriter
    from riav_ros.bag.repair import main as repair_main

    full = tmp / "full.mcap"
    with BagWriter(full, chunk_size=4096, flush_period_s=1e9) as writer:  # chunks by size only: the same file each run
        for i in range(200):
            image = Image(height=16, width=32, encoding="rgb8", step=96)
            image.data = bytes((i * 7 + k) % 256 for k in range(16 * 32 * 3))
            writer.write("/cam/image_raw", image, START_NS + i * 10**7)
    cut = tmp / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) * 6 // 10])
    try:
        with open(cut, "rb") as fh:
            make_reader(fh).get_summary()
        before = "strict reader opened the cut file"
    except Exception as exc:  # noqa: BLE001 - whatever mcap raises is the outcome shown
        before = f"strict reader before: {type(exc).__name__}"
    probe.feeding()
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        code = repair_main([str(cut), "-o", str(tmp / "repaired.mcap")])
    with open(tmp / "repaired.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    with open(tmp / "repaired.mcap", "rb") as fh:
        messages = sum(1 for _ in make_reader(fh).iter_messages())
    return Result(size_text(cut.stat().st_size), f"{before}; riav-bag-repair exit {code}; strict reader after: "
                  f"summary read ({len(summary.chunk_indexes)} chunk indexes), {messages} of 200 messages")


def case_onnx_cache_corrupt(tmp: Path, probe: Probe) -> Result:
    """A cached graph of a tiny random model (96x64, T=1), its middle half of bytes flipped, then asked for again."""
    import logging

    import numpy as np
    import torch

    import riav_core
    from riav_core.export import ExportSpec, OnnxCache, file_sha256, weights_sha256

    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = riav_core.build_model("base").eval()
    weights = weights_sha256(model)
    spec = ExportSpec(1, 96, 64, 2)
    cache = OnnxCache(tmp / "cache")
    entry = cache.get(model, spec, weights)
    good = file_sha256(entry.onnx)
    data = np.fromfile(entry.onnx, dtype=np.uint8)
    data[len(data) // 4: 3 * len(data) // 4] ^= 0xFF
    data.tofile(entry.onnx)
    warnings: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: warnings.append(record.getMessage())  # type: ignore[method-assign]
    logging.getLogger("riav_core.export.cache").addHandler(handler)
    probe.feeding()
    started = time.perf_counter()
    again = cache.get(model, spec, weights)
    seconds = time.perf_counter() - started
    same = file_sha256(again.onnx) == good
    detected = next((w for w in warnings if "discarded" in w), "no warning")
    problem = detected.split("(", 1)[-1].split(")", 1)[0]  # "... discarded (PROBLEM); exporting it again"
    return Result(size_text(entry.onnx.stat().st_size), f"{problem}; re-exported in {seconds:.1f} s, hash equals the "
                  f"first export: {same}")


def case_replay_png_bomb(tmp: Path, probe: Probe) -> Result:
    """riav-replay of a 6-frame PNG CompressedImage bag (96x64) with one 69-byte 60000x60000 PNG between frames."""
    import contextlib
    import io
    import re

    import cv2
    import numpy as np

    from riav_ros.bag import BagReader, BagWriter
    from riav_ros.tools.demo import DEMO_TOPICS, make_demo_bag
    from riav_ros.tools.replay import main as replay_main

    demo = make_demo_bag(tmp / "demo.mcap", frames=6, width=96, height=64, fps=3.0).path
    bag = tmp / "hostile.mcap"
    image_topic = DEMO_TOPICS.image + "/compressed"
    images = 0
    with BagReader(demo) as reader, BagWriter(bag) as writer:
        for m in reader.messages():
            if m.topic == DEMO_TOPICS.gt_depth:
                continue
            if m.topic != DEMO_TOPICS.image:
                writer.write(m.topic, m.msg, m.log_time_ns)
                continue
            rgb = np.frombuffer(bytes(m.msg.data), np.uint8).reshape(m.msg.height, m.msg.width, 3)
            png = compressed_image("rgb8; png compressed bgr8",
                                   cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes())
            png.header = m.msg.header
            writer.write(image_topic, png, m.log_time_ns)
            images += 1
            if images == 3:  # after the third frame: the hostile one, 1 ms later
                bomb = compressed_image("rgb8; png compressed bgr8", png_claiming(60000, 60000))
                bomb.header = m.msg.header
                bomb.header.stamp.nanosec = (bomb.header.stamp.nanosec + 1_000_000) % 10**9
                writer.write(image_topic, bomb, m.log_time_ns + 1_000_000)
    checkpoint = tiny_checkpoint(tmp / "tiny.pt")
    probe.feeding()
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        code = replay_main([str(bag), "-o", str(tmp / "depth.mcap"), "-q", "--threads", "1", "-p",
                            f"checkpoint:={checkpoint}", "-p", "inference_width:=96", "-p", "inference_height:=64",
                            "-p", "gru_iters:=2"])
    text = out.getvalue()
    drops = re.search(r"drops: ([^\n]*)", text)
    counts = re.search(r"frames \d+ \| synced \d+ \| keyframes \d+ \| predictions \d+", text)
    return Result(size_text(bag.stat().st_size), f"exit {code}; drops: {drops.group(1) if drops else 'none'}; "
                                      f"{counts.group(0) if counts else short(text, 80)}")


# -- the cases ------------------------------------------------------------------------------------------------

CASES: dict[str, Case] = {case.name: case for case in [
    Case("png_ihdr_60000", "PNG IHDR 60000x60000 as CompressedImage",
         _image_case(lambda: compressed_image("rgb8; png compressed bgr8", png_claiming(60000, 60000)))),
    Case("jpeg_sof_65000", "JPEG SOF 65000x65000",
         _image_case(lambda: compressed_image("rgb8; jpeg compressed bgr8", jpeg_claiming(65000, 65000)))),
    Case("png_mono_8192", "mono PNG 8192x8192 (real pixels)",
         _image_case(lambda: compressed_image("mono8; png compressed mono8", black_png(8192)))),
    Case("png_mono_8192_allowed", "the same with max_image_pixels:=67108864",
         _image_case(lambda: compressed_image("mono8; png compressed mono8", black_png(8192)), 8192 * 8192)),
    Case("png_mono_16384", "mono PNG 16384x16384 (real pixels)",
         _image_case(lambda: compressed_image("mono8; png compressed mono8", black_png(16384)))),
    Case("tiff_as_jpeg", "TIFF 512x512 labelled \"jpeg\"", _image_case(_other_format(".tiff"))),
    Case("webp_as_jpeg", "WebP 512x512 labelled \"jpeg\"", _image_case(_other_format(".webp"))),
    Case("bmp_as_jpeg", "BMP 512x512 labelled \"jpeg\"", _image_case(_other_format(".bmp"))),
    Case("compressed_depth_bomb", "compressedDepth with a 16-bit PNG claiming 60000x60000", case_compressed_depth_bomb),
    Case("mcap_cut_zstd_chunk", "MCAP cut inside a zstd chunk claiming 8 KB, inflating to 256 MiB",
         _bag_case(build_cut_chunk)),
    Case("mcap_zstd_bomb", "MCAP whole zstd chunk of 256 MiB (claimed honestly)", _bag_case(build_zstd_whole_chunk)),
    Case("mcap_zstd_bomb_budget_64", "the same with --max-decompressed-mib 64", _bag_case(build_zstd_whole_chunk, 64)),
    Case("mcap_lz4_bomb", "MCAP lz4 chunk claiming 8 KB, inflating to 256 MiB", _bag_case(build_lz4_liar)),
    Case("db3_zstd_bomb", "sqlite3 bag, per-message zstd, one message inflating to 256 MiB", _bag_case(build_db3_bomb)),
    Case("schema_300x300", "schema B[300] -> C[300] -> uint8[0], 4-byte message",
         _bag_case(_schema_bag(f"B[300] b{SEP}MSG: bench_msgs/B\nC[300] c{SEP}MSG: bench_msgs/C\nuint8[0] x\n"))),
    Case("schema_200x200x200", "schema B[200] -> C[200] -> D[200] -> uint8[0]",
         _bag_case(_schema_bag(f"B[200] b{SEP}MSG: bench_msgs/B\nC[200] c{SEP}MSG: bench_msgs/C\nD[200] d{SEP}"
                               f"MSG: bench_msgs/D\nuint8[0] x\n"))),
    Case("topic_10kb", "10 KB topic name, undecodable message", case_long_topic),
    Case("sqlite_path_question_mark", "sqlite3 bag at a?b.db3 beside a decoy a", case_sqlite_question_mark),
    Case("tf_cycle", "TF cycle camera -> map under map -> odom -> camera", case_tf_cycle),
    Case("tf_chain_8000", "TF chain of 8000 links", case_tf_chain),
    Case("tf_200k_out_of_order", "200k TF stamps shuffled within each second, 10 s window", _tf_out_of_order(10.0)),
    Case("tf_200k_out_of_order_replay", "the same, replay's unbounded window", _tf_out_of_order(float("inf"))),
    Case("finetune_planted_last_pt", "riav-finetune work dir with a planted last.pt pickle", case_planted_last_pt),
    Case("cut_mcap_repair", "MCAP cut at 60 % -> riav-bag-repair -> make_reader", case_cut_mcap_repair),
    Case("onnx_cache_corrupt", "ONNX cache entry with half its bytes flipped", case_onnx_cache_corrupt),
    Case("replay_png_bomb", "riav-replay of a bag with a 60000x60000 PNG frame", case_replay_png_bomb),
]}


def run_case(name: str) -> dict[str, Any]:
    """Run one case in this process; the JSON-ready row (peak RSS is this process's, so use a fresh one)."""
    case = CASES[name]
    probe = Probe()
    with tempfile.TemporaryDirectory(prefix=f"hostile_{name}_") as tmp:
        try:
            result = case.run(Path(tmp), probe)
        except Exception as exc:  # noqa: BLE001 - an unexpected exception is the outcome of the case
            result = Result("n/a", f"raised {type(exc).__name__}: {exc}")
        end = time.perf_counter()
    peak = peak_rss_mib()
    baseline = probe.baseline_mib if probe.baseline_mib is not None else peak
    return {"case": name, "input_size": result.input_size, "outcome": short(result.outcome.replace(tmp, "$TMP")),
            "peak_rss_mib": round(peak, 1), "baseline_rss_mib": round(baseline, 1),
            "seconds": round(end - probe.started, 5) if probe.started is not None else None}


def run_in_child(name: str) -> dict[str, Any]:
    """The case in a fresh interpreter; a child that dies or prints no row is reported with its exit status."""
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    try:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--case", name], capture_output=True,
                              text=True, env=env, timeout=CASE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return {"case": name, "input_size": "n/a", "outcome": f"no result within {CASE_TIMEOUT_S} s",
                "peak_rss_mib": None, "baseline_rss_mib": None, "seconds": None}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    tail = short(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "", 100)
    return {"case": name, "input_size": "n/a", "outcome": f"process exit status {proc.returncode}: {tail}",
            "peak_rss_mib": None, "baseline_rss_mib": None, "seconds": None}


def table(rows: list[dict[str, Any]]) -> str:
    def cell(text: Any) -> str:
        return "n/a" if text is None else str(text).replace("|", "\\|")

    lines = ["| case | input | input size | outcome | peak RSS MiB | added over baseline MiB | seconds |",
             "|---|---|---|---|---|---|---|"]
    for row in rows:
        peak, base = row["peak_rss_mib"], row["baseline_rss_mib"]
        added = None if peak is None or base is None else f"{peak - base:.1f}"
        seconds = None if row["seconds"] is None else f"{row['seconds']:.3g}"
        lines.append(f"| {row['case']} | {cell(CASES[row['case']].what)} | {cell(row['input_size'])} | "
                     f"{cell(row['outcome'])} | {cell(peak)} | {cell(added)} | {cell(seconds)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=sorted(CASES), help="run one case here and print its JSON line")
    parser.add_argument("--only", help="comma-separated case names (default: all)")
    args = parser.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(args.case)))
        return 0
    names = [n.strip() for n in args.only.split(",") if n.strip()] if args.only else list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        parser.error(f"unknown cases {unknown}; known: {', '.join(CASES)}")
    from stamp import measurement_stamp

    started = time.perf_counter()
    rows = []
    for name in names:
        rows.append(run_in_child(name))
        print(f"{name}: {rows[-1]['outcome']}", file=sys.stderr, flush=True)
    print(measurement_stamp(1))
    print(f"{len(rows)} cases, one process each, {time.perf_counter() - started:.0f} s in all "
          f"(load average {os.getloadavg()[0]:.1f})")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
