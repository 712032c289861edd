"""Reading a Foxglove MCAP file back as Foxglove would: every message decoded with its channel's schema.

Floor 5 (the application), second rank of ``formation/``: :func:`iter_messages`
(every message, decoded) and :func:`check` (does each decode, count them per
topic), with the ``mcap`` package and protobuf; no foxglove-sdk.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError, Message
from mcap.reader import make_reader

__all__ = ["check", "iter_messages"]


class _ProtobufDecoder:
    def __init__(self, topic: str, schema: Any) -> None:
        try:
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            pool = descriptor_pool.DescriptorPool()
            for fd in _dependency_order(fds.file):
                pool.Add(fd)
            self.cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        except (DecodeError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{topic}: schema {schema.name!r} is not a usable protobuf FileDescriptorSet: {exc}"
                             ) from exc
        self.topic = topic

    def __call__(self, data: bytes) -> Message:
        try:
            msg = self.cls.FromString(data)
        except DecodeError as exc:
            raise ValueError(f"{self.topic}: a message does not decode as {self.cls.DESCRIPTOR.full_name}: {exc}"
                             ) from exc
        bad = _non_finite(msg)
        if bad is not None:
            raise ValueError(f"{self.topic}: a message carries a non-finite number in {bad}")
        return msg


def _dependency_order(files: Iterable[descriptor_pb2.FileDescriptorProto]) -> list[descriptor_pb2.FileDescriptorProto]:
    by_name = {f.name: f for f in files}
    done: dict[str, descriptor_pb2.FileDescriptorProto] = {}

    def visit(name: str) -> None:
        if name in done or name not in by_name:
            return
        for dep in by_name[name].dependency:
            visit(dep)
        done[name] = by_name[name]

    for name in by_name:
        visit(name)
    return list(done.values())


def _repeated(field: FieldDescriptor) -> bool:
    flag = getattr(field, "is_repeated", None)
    if flag is not None:
        return bool(flag)
    # protobuf < 5.29 has no is_repeated but a label; 7.x (and its stubs, types-protobuf) has no label
    return getattr(field, "label", None) == FieldDescriptor.LABEL_REPEATED


def _non_finite(msg: Message, where: str = "") -> str | None:
    """The path of the first NaN or infinite float in ``msg``, or None."""
    for field, value in msg.ListFields():
        name = f"{where}.{field.name}" if where else field.name
        values = value if _repeated(field) else [value]
        if field.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
            for v in values:
                if not math.isfinite(v):
                    return name
        elif field.type == FieldDescriptor.TYPE_MESSAGE:
            if hasattr(values, "values") and not isinstance(values, list):
                values = list(values.values())  # a map field
            for v in values:
                if isinstance(v, Message) and (bad := _non_finite(v, name)) is not None:
                    return bad
    return None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "object": (dict,), "array": (list,), "string": (str,), "boolean": (bool,), "null": (type(None),),
    "number": (int, float), "integer": (int,),
}


def _json_check(value: Any, schema: dict[str, Any], where: str) -> None:
    """A light JSON-schema check: ``type``, ``required``, ``properties``, ``items``, ``additionalProperties``."""
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else list(kinds)
        ok = any(isinstance(value, _JSON_TYPES.get(k, object)) and not (k in ("number", "integer")
                                                                          and isinstance(value, bool))
                 for k in kinds)
        if not ok:
            raise ValueError(f"{where}: expected {' or '.join(kinds)}, got {json.dumps(value)[:60]}")
    if isinstance(value, dict):
        missing = [k for k in schema.get("required", []) if k not in value]
        if missing:
            raise ValueError(f"{where}: required {', '.join(missing)} missing")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties")
        for k, v in value.items():
            sub = props.get(k, extra if isinstance(extra, dict) else None)
            if sub is not None:
                _json_check(v, sub, f"{where}.{k}")
    elif isinstance(value, list) and isinstance(schema.get("items"), dict):
        for idx, v in enumerate(value):
            _json_check(v, schema["items"], f"{where}[{idx}]")


class _JsonDecoder:
    def __init__(self, topic: str, schema: Any) -> None:
        try:
            self.schema = json.loads(schema.data) if schema.data else {}
        except ValueError as exc:
            raise ValueError(f"{topic}: schema {schema.name!r} is not JSON: {exc}") from exc
        if not isinstance(self.schema, dict) or not self.schema:
            raise ValueError(f"{topic}: schema {schema.name!r} is an empty or non-object JSON schema")
        self.topic = topic

    def __call__(self, data: bytes) -> Any:
        try:
            doc = json.loads(data, parse_constant=_reject_constant)
        except ValueError as exc:
            raise ValueError(f"{self.topic}: a message is not JSON (NaN and Infinity are not): {exc}") from exc
        _json_check(doc, self.schema, self.topic)
        return doc


def _decoder(topic: str, message_encoding: str, schema: Any) -> _ProtobufDecoder | _JsonDecoder:
    if schema is None:
        raise ValueError(f"{topic}: channel has no schema (Foxglove cannot decode it)")
    if schema.encoding == "protobuf" and message_encoding == "protobuf":
        return _ProtobufDecoder(topic, schema)
    if schema.encoding == "jsonschema" and message_encoding == "json":
        return _JsonDecoder(topic, schema)
    raise ValueError(f"{topic}: unknown schema encoding {schema.encoding!r} with message encoding "
                     f"{message_encoding!r} (expected protobuf or jsonschema + json)")


def iter_messages(path: str | os.PathLike[str]) -> Iterator[tuple[str, int, Any]]:
    """Every message of a Foxglove MCAP file in file order, decoded: ``(topic, log_time_ns, message)``.

    A protobuf message is an instance of the class its schema's
    FileDescriptorSet describes (``msg.entities[0].spheres[0].pose.position.x``),
    a JSON message a dict. Raises ValueError as :func:`check` does.
    """
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError(f"{path}: no summary section (not a complete MCAP file)")
        decoders: dict[int, _ProtobufDecoder | _JsonDecoder] = {}
        for cid, ch in summary.channels.items():
            decoders[cid] = _decoder(ch.topic, ch.message_encoding, summary.schemas.get(ch.schema_id)
                                     if ch.schema_id else None)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            decode = decoders.get(channel.id)
            if decode is None:
                raise ValueError(f"{channel.topic}: channel missing from the summary")
            yield channel.topic, message.log_time, decode(message.data)


def check(path: str | os.PathLike[str]) -> dict[str, int]:
    """Verify that Foxglove can decode every message of an MCAP file, and count them per topic.

    Every channel must have a schema of a known encoding: ``protobuf`` (its
    data a FileDescriptorSet naming the schema's message) with protobuf
    messages, or ``jsonschema`` with JSON messages. Every message is decoded:
    protobuf through the FileDescriptorSet, JSON with :func:`json.loads` and a
    light check against its schema (types, required properties). No message may
    carry NaN or infinity, and a channel's log times may not decrease.

    Returns
    -------
    dict of str to int
        Message count per topic, for every channel of the file (sorted by topic).

    Raises
    ------
    ValueError
        Naming the topic: a channel without a schema or with an unknown
        encoding, a message that does not decode or breaks its schema, a
        non-finite number, a log time going back.
    """
    counts: dict[str, int] = {}
    last: dict[str, int] = {}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is not None:
        counts = {ch.topic: 0 for ch in summary.channels.values()}
    for topic, log_time, _msg in iter_messages(path):
        if log_time < last.get(topic, 0):
            raise ValueError(f"{topic}: log time {log_time} ns goes back (after {last[topic]} ns)")
        last[topic] = log_time
        counts[topic] = counts.get(topic, 0) + 1
    return dict(sorted(counts.items()))
