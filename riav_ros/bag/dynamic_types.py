"""CDR of message types with no installed rclpy class, decoded from the definition the bag itself carries.

Why: the pip install has the common message packages but not, e.g., ``tf2_msgs``, so ``/tf`` and
``/tf_static`` could not be read. rosbag2 stores each type's full definition (``ros2msg`` or ``ros2idl``
text) in the bag; rosbags turns that text into a decoder. A bag without definitions (sqlite3 bags before
Iron) falls back to rosbags' built-in ROS 2 Jazzy types.

The decoded objects are rosbags dataclasses with the ROS field names (``msg.transforms[0].header.stamp.sec``),
read like rclpy messages; they are not rclpy objects and cannot be re-serialised with rclpy.
"""
from __future__ import annotations

import functools
from typing import Any, Callable

from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

__all__ = ["SchemaDecoders", "Decoder"]

Decoder = Callable[[bytes], Any]


@functools.lru_cache(maxsize=1)
def _builtin_store() -> Any:
    return get_typestore(Stores.ROS2_JAZZY)


class SchemaDecoders:
    """Decoders by type name, built once per type from the schema encoding and text handed in."""

    def __init__(self) -> None:
        self._decoders: dict[str, Decoder | None] = {}

    def get(self, type_name: str, encoding: str, text: str) -> Decoder | None:
        """A function CDR bytes -> message, or None when neither the schema nor the built-in types define it.

        Raises nothing for a bad schema: an unparsable definition falls back to the built-in types.
        """
        if type_name not in self._decoders:
            self._decoders[type_name] = self._build(type_name, encoding, text)
        return self._decoders[type_name]

    @staticmethod
    def _build(type_name: str, encoding: str, text: str) -> Decoder | None:
        store = None
        if text.strip() and encoding in ("ros2msg", "ros2idl"):
            try:
                types = get_types_from_msg(text, type_name) if encoding == "ros2msg" else _idl_types(text)
                store = get_typestore(Stores.EMPTY)
                store.register(types)
            except Exception:  # noqa: BLE001 - rosbags raises several parser errors; the fallback covers them
                store = None
        if store is None or type_name not in store.types:
            store = _builtin_store()
            if type_name not in store.types:
                return None
        return functools.partial(store.deserialize_cdr, typename=type_name)


def _idl_types(text: str) -> dict:
    """A ros2idl schema: one IDL, or several separated by ``====...`` lines headed ``IDL: pkg/msg/Type``."""
    separator = "=" * 80 + "\n"
    types: dict = {}
    if text.startswith(separator + "IDL: "):
        for part in text.split(separator)[1:]:
            types.update(get_types_from_idl(part.split("\n", 1)[1]))
    else:
        types.update(get_types_from_idl(text))
    return types
