"""rosbag2-compatible MCAP bags without a ROS install: write them, read them (also damaged ones), replay them;
read sqlite3 bags too.

Writing (``ros2 bag record`` layout by default)::

    from riav_ros.bag import BagWriter
    with BagWriter('run1') as w:                         # run1/run1_0.mcap + run1/metadata.yaml
        w.add_topic('/cam/image_raw', 'sensor_msgs/msg/Image', qos=qos_profile_sensor_data)
        w.write('/cam/image_raw', image_msg, log_time_ns)   # a message, or CDR bytes as recorded
        w.write('/cam/pose', pose_msg, log_time_ns)         # add_topic is implicit for messages
    BagWriter('run1.mcap')                               # one bare file (a '.mcap' path means bare_file)
    BagWriter(path, overwrite=True)                      # replace an existing output (refused otherwise)
    w.flush()                                            # close the open chunk and fsync: survives kill -9

Reading (a bag directory with or without metadata.yaml, a bare .mcap, or a sqlite3 bag: a directory with
``.db3`` + metadata.yaml or one ``.db3``; ``open_bag`` picks the reader by content, BagReader for MCAP,
RosbagsReader for sqlite3, see riav_ros.bag.opening)::

    from riav_ros.bag import open_bag
    with open_bag('run1') as r:
        r.topics                     # {'/cam/image_raw': TopicInfo(type=..., count=..., qos=[...], ...)}
        for topic, type_name, t_ns, msg in r.messages(topics=['/cam/image_raw'], start_ns=a, end_ns=b):
            ...                      # log-time order, start_ns <= t_ns < end_ns, rclpy message objects
        for raw in r.raw_messages():
            raw.data                 # the recorded CDR bytes (what a raw publisher sends)
        r.skipped                    # Counter of what the last pass could not deliver, by reason

Types with no installed rclpy class (``tf2_msgs/msg/TFMessage`` has no pip wheel) are decoded from the
definition the bag records (riav_ros.bag.dynamic_types) into rosbags objects with the ROS field names.

What the files contain, and why: schemas are ``ros2msg`` with the full definition text built exactly as
rosbag2 builds it from the ``.msg`` files that the message wheels install under ``<prefix>/share``
(readers without a type store, e.g. rosbags' AnyReader, decode from that text); messages are CDR from
``rclpy.serialization``; channels carry ``offered_qos_profiles`` (rosbag2 v9 YAML) and ``topic_type_hash``;
the ``rosbag2`` metadata record and the Statistics record are what ``ros2 bag play`` of a bare file needs.

Damaged bags never raise out of iteration: a missing or inconsistent summary/index (recorder killed, file
cut short, bytes shifted) switches to a linear scan of the data section, corrupt chunks (CRC, decompression)
are dropped, garbage is skipped up to the next valid chunk, a chunk cut by the end of the file is salvaged up
to its last complete message, and messages of unknown channels/types or that fail to deserialize are
dropped. A summary that parses but fails its CRC is not used as an index; its channel definitions are used
only for channels that nothing in the data section defines (a damaged first chunk). Each case is counted in ``reader.skipped`` (keys below), described in ``reader.problems`` and
logged as a warning on the ``riav_ros.bag`` logger.

``skipped`` keys: ``corrupt_chunk``, ``truncated_chunk`` (salvaged up to the cut), ``lost_messages`` (in
dropped chunks, when the index can count them), ``garbage_bytes``, ``truncated_record``,
``unknown_channel``, ``unknown_schema``, ``unsupported_encoding``, ``unknown_type`` (neither installed nor
defined by the bag), ``deserialize_error``, ``decompression_limit`` (a chunk or message over
``BagLimits.max_decompressed_bytes``), ``object_limit`` (a message whose schema could make more than
``BagLimits.max_decoded_objects`` objects; riav_ros.bag.limits); sqlite3 bags: ``corrupt_storage`` (the
database failed mid-read), ``corrupt_message`` (a per-message zstd message that does not decompress).

Open writers are finished at interpreter exit (atexit) and when a ``with`` block ends by an exception,
KeyboardInterrupt included. A SIGTERM only gets there if the program turns it into an exception (rclpy's
handler does: ``ExternalShutdownException`` out of ``spin``). A SIGKILLed writer (or a power cut) leaves a
file without summary that holds every chunk flushed before: ``flush()`` and the first write after
``flush_period_s`` (default 1 s) close the open chunk and fsync the file; BagReader and mcap's
StreamReader read such a file up to its last complete chunk (BagReader also salvages a chunk cut short).

A failed write of the file (disk full, file size limit, I/O error) raises ``BagWriteError`` (an OSError) and
every later call raises it again: nothing more is written into a file whose last record may be half done.
``close()`` then cuts the file back to its last whole chunk and ends it there (DataEnd, a Footer without
summary, the magic), so every MCAP reader reads all messages before the failure; ``metadata.yaml`` counts
those, and ``close()`` raises the error too.

Overwriting (output_safety): ``overwrite=True`` replaces only the files the writer writes (the bare
file, or ``<dir>/<dir>_0.mcap`` and ``metadata.yaml``); a bag directory holding anything else is refused,
and a symlink at an output path is replaced, never written through.
"""
from __future__ import annotations

from riav_ros.bag.limits import BagLimits
from riav_ros.bag.qos import playback_qos, qos_to_dicts
from riav_ros.bag.opening import open_bag
from riav_ros.bag.reader import BagReader
from riav_ros.bag.reader_base import BagMessage, BagReaderBase, RawMessage, TopicInfo
from riav_ros.bag.schema import message_class, message_definition, normalize_type_name, type_hash
from riav_ros.bag.writer import BagWriteError, BagWriter

# Public too, though outside __all__:
from riav_ros.bag.reader_base import BagError  # noqa: F401
from riav_ros.bag.writer import LIBRARY, METADATA_VERSION, ROS_DISTRO  # noqa: F401

__all__ = ["BagWriter", "BagWriteError", "open_bag", "BagReader", "BagReaderBase", "BagLimits", "BagMessage",
           "RawMessage", "TopicInfo", "message_definition", "type_hash", "message_class", "normalize_type_name",
           "qos_to_dicts", "playback_qos"]
