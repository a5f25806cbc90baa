"""CDR of message types with no installed rclpy class, decoded from the definition the bag itself carries.

Why: the pip install has the common message packages but not, e.g., ``tf2_msgs``, so ``/tf`` and
``/tf_static`` could not be read. rosbag2 stores each type's full definition (``ros2msg`` or ``ros2idl``
text) in the bag; rosbags turns that text into a decoder. A bag without definitions (sqlite3 bags before
Iron) falls back to rosbags' built-in ROS 2 Jazzy types.

The decoded objects are rosbags dataclasses with the ROS field names (``msg.transforms[0].header.stamp.sec``),
read like rclpy messages; they are not rclpy objects and cannot be re-serialised with rclpy.

A schema comes from the bag, so it may be hostile: fixed arrays of empty structs nested three deep turn a
4-byte message into millions of objects, and rosbags writes one line of decoder code per element of a fixed
array of structs or strings. Before a decoder is built and before each message is decoded, the objects the
message can create are bounded from the schema and the message length (``ObjectBound``); a message over
``max_objects`` raises DecodeLimit instead of being decoded.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from riav_core.text import clip_repr

from riav_ros.bag.limits import BagLimits

__all__ = ["SchemaDecoders", "Decoder", "DecodeLimit", "ObjectBound", "object_bound"]

Decoder = Callable[[bytes], Any]
_CDR_HEADER = 4
_PRIMITIVE_SIZES = {"bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2, "int32": 4,
                    "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8}
_STRING_MIN = 4        # the length field (rosbags also requires the NUL in a sequence: 5)
_SEQUENCE_MIN = 4      # the element count
_MAX_UNROLLED = 65_536  # elements of fixed arrays of structs/strings per type: rosbags emits code for each


class DecodeLimit(ValueError):
    """A message (or its schema) would create more objects than the bound allows; nothing was decoded."""


@dataclass(frozen=True)
class ObjectBound:
    """Decoding ``n`` bytes of this type creates at most ``fixed + per_byte * n`` objects; it reads >= ``min_size``.

    Why linear in ``n``: a sequence's count comes from the data, but each element reads at least its
    ``min_size`` bytes (a sequence of a type that reads none is refused), so the elements cost bytes; fixed
    arrays cost no bytes but are in the schema."""

    fixed: float
    per_byte: float
    min_size: int

    def objects(self, n_bytes: int) -> float:
        return self.fixed + self.per_byte * n_bytes


def object_bound(store: Any, type_name: str) -> ObjectBound:
    """The bound for ``type_name`` in a rosbags type store; DecodeLimit for a recursive or over-unrolled schema."""
    bounds: dict[str, ObjectBound] = {}
    active: set[str] = set()

    def field(desc: Any) -> ObjectBound:
        kind, arg = desc
        if kind == Nodetype.NAME:
            return struct(arg)
        if kind == Nodetype.BASE:
            name = arg[0]
            return ObjectBound(1, 0, _STRING_MIN if name == "string" else _PRIMITIVE_SIZES.get(name, 0))
        sub, length = arg
        if kind == Nodetype.ARRAY:
            if sub[0] == Nodetype.BASE and sub[1][0] != "string":      # one numpy array
                return ObjectBound(1, 0, length * _PRIMITIVE_SIZES.get(sub[1][0], 0))
            element = field(sub)
            return ObjectBound(1 + length * element.fixed, element.per_byte, length * element.min_size)
        if sub[0] == Nodetype.BASE and sub[1][0] != "string":          # a sequence into one numpy array
            return ObjectBound(1, 0, _SEQUENCE_MIN)
        element = field(sub)
        if element.min_size == 0:  # rosbags checks the count against the bytes left, which such elements keep
            raise DecodeLimit(f"a sequence of {clip_repr(sub[1])}, a type that takes no bytes")
        return ObjectBound(1, element.fixed / element.min_size + element.per_byte, _SEQUENCE_MIN)

    def struct(name: str) -> ObjectBound:
        if name in bounds:
            return bounds[name]
        if name in active:
            raise DecodeLimit(f"the schema of {clip_repr(name)} contains itself")
        if name not in store.fielddefs:
            raise LookupError(f"the schema uses {clip_repr(name)} without defining it")
        active.add(name)
        fields = store.fielddefs[name][1]
        unrolled = sum(d[1][1] for _, d in fields if d[0] == Nodetype.ARRAY and
                       (d[1][0][0] == Nodetype.NAME or d[1][0][1][0] == "string"))
        if unrolled > _MAX_UNROLLED:
            raise DecodeLimit(f"{clip_repr(name)} has fixed arrays of {unrolled} structs or strings "
                              f"(at most {_MAX_UNROLLED})")
        parts = [field(d) for _, d in fields]
        bound = ObjectBound(1 + sum(p.fixed for p in parts), max((p.per_byte for p in parts), default=0),
                            sum(p.min_size for p in parts))
        active.discard(name)
        bounds[name] = bound
        return bound

    return struct(type_name)


@functools.lru_cache(maxsize=1)
def _builtin_store() -> Any:
    return get_typestore(Stores.ROS2_JAZZY)


class SchemaDecoders:
    """Decoders by type name, built once per type from the schema encoding and text handed in."""

    def __init__(self, max_objects: int = BagLimits().max_decoded_objects) -> None:
        self._decoders: dict[str, Decoder | None] = {}
        self.max_objects = max_objects

    def get(self, type_name: str, encoding: str, text: str) -> Decoder | None:
        """A function CDR bytes -> message, or None when neither the schema nor the built-in types define it.

        Raises nothing for a bad schema: an unparsable definition falls back to the built-in types; the
        decoder raises DecodeLimit for a message over ``max_objects`` (every message, for a schema that is
        recursive or unrolls too far).
        """
        if type_name not in self._decoders:
            self._decoders[type_name] = self._build(type_name, encoding, text)
        return self._decoders[type_name]

    def _build(self, type_name: str, encoding: str, text: str) -> Decoder | None:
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
        try:
            bound = object_bound(store, type_name)
        except (DecodeLimit, LookupError, RecursionError) as exc:  # RecursionError: thousands of nested types
            return functools.partial(_refuse, exc)
        return functools.partial(_bounded_decode, store, type_name, bound, self.max_objects)


def _refuse(reason: Exception, data: bytes) -> Any:
    """The decoder of a schema refused as a whole: every message raises the reason."""
    raise type(reason)(*reason.args)


def _bounded_decode(store: Any, type_name: str, bound: ObjectBound, max_objects: int, data: bytes) -> Any:
    """``store.deserialize_cdr`` of a message whose bound is within ``max_objects``; DecodeLimit otherwise."""
    worst = bound.objects(max(len(data) - _CDR_HEADER, 0))
    if worst > max_objects:
        raise DecodeLimit(f"its schema lets {len(data)} bytes decode into up to {worst:.0f} objects, over the "
                          f"limit of {max_objects} (max_decoded_objects)")
    return store.deserialize_cdr(data, typename=type_name)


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
