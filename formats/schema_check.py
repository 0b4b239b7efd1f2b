"""Whether a topic's embedded schema describes its messages as we decode them.

An MCAP schema record carries a name and, for protobuf, the ``FileDescriptorSet`` its messages
were encoded with. Protobuf decodes by field *number*: a file whose ``foxglove.CameraCalibration``
numbers ``width`` and ``height`` the other way round decodes without an error into a camera of
swapped size. So a name is not enough: :func:`schema_mismatch` compares the file's descriptor of
the message, and of every message it reaches through its fields, with ours.

Compatible evolution is accepted: fields that one side lacks (decoded as unset, which the
readers then check like any missing value). Refused: a field of ours whose number, type,
cardinality or message type differs in the file, and a number of ours that the file gives to
a field of another name. The schema we write ourselves matches byte for byte (the fast path).
"""

from __future__ import annotations

import functools
from typing import Any

from google.protobuf.descriptor_pb2 import DescriptorProto, FieldDescriptorProto, FileDescriptorSet
from google.protobuf.message import DecodeError
from mcap_protobuf.schema import build_file_descriptor_set

from handreplay.schemas.messages import MESSAGE_TYPES


def _messages(fds: FileDescriptorSet) -> dict[str, DescriptorProto]:
    """Every message of a descriptor set (nested ones too) by full name, with a leading dot."""
    out: dict[str, DescriptorProto] = {}

    def add(prefix: str, messages: Any) -> None:
        for message in messages:
            name = f"{prefix}.{message.name}"
            out.setdefault(name, message)
            add(name, message.nested_type)

    for file in fds.file:
        add(f".{file.package}" if file.package else "", file.message_type)
    return out


@functools.cache
def _ours(name: str) -> tuple[bytes, dict[str, DescriptorProto]]:
    fds = build_file_descriptor_set(MESSAGE_TYPES[name])
    return fds.SerializeToString(), _messages(fds)


def _type_text(field: FieldDescriptorProto) -> str:
    kind = FieldDescriptorProto.Type.Name(field.type).removeprefix("TYPE_").lower()
    repeated = "repeated " if field.label == FieldDescriptorProto.LABEL_REPEATED else ""
    return f"{repeated}{field.type_name.lstrip('.') if field.type_name else kind}"


def schema_mismatch(name: str, data: bytes) -> str | None:
    """None when ``data`` describes message ``name`` (one of ``MESSAGE_TYPES``) as ours does, else what differs."""
    ours_bytes, ours = _ours(name)
    if data == ours_bytes:
        return None
    try:
        theirs = _messages(FileDescriptorSet.FromString(data))
    except DecodeError:
        return "its schema data is not a protobuf FileDescriptorSet"
    todo, seen = [f".{name}"], set()
    while todo:
        full = todo.pop()
        if full in seen or full not in ours:
            continue
        seen.add(full)
        mine, other = ours[full], theirs.get(full)
        if other is None:
            return f"its schema does not define {full.lstrip('.')}"
        by_name = {f.name: f for f in other.field}
        by_number = {f.number: f for f in other.field}
        for field in mine.field:
            if field.type_name:
                todo.append(field.type_name)
            same_name = by_name.get(field.name)
            if same_name is not None and (same_name.number, same_name.type, same_name.label, same_name.type_name) != (
                    field.number, field.type, field.label, field.type_name):
                return (f"its schema has {full.lstrip('.')}.{field.name} as field {same_name.number} "
                        f"({_type_text(same_name)}), ours as field {field.number} ({_type_text(field)})")
            same_number = by_number.get(field.number)
            if same_number is not None and same_number.name != field.name:
                return (f"its schema numbers {full.lstrip('.')}.{same_number.name} {field.number}, "
                        f"which is {field.name} in ours")
    return None
