"""The generated protobuf code is up to date, loads alone, and matches the documented contract."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf.descriptor_pb2 import DescriptorProto, FileDescriptorProto, FileDescriptorSet

import handreplay.schemas as S
from handreplay.schemas import generate
from handreplay.schemas.arrays import decode_array, encode_array
from handreplay.schemas.messages import MESSAGE_TYPES
from handreplay.schemas.v1 import handreplay_pb2 as pb

TOPICS_MD = Path(S.__file__).with_name("TOPICS.md")


def test_generated_module_records_the_current_proto_hash() -> None:
    recorded = generate.recorded_sha256()
    assert recorded is not None, f"{generate.GENERATED_PATH} has no source-sha256 header"
    assert recorded == generate.proto_sha256(), (
        "schemas/v1/handreplay_pb2.py is stale: run "
        "`python schemas/generate.py --python /tmp/venv-protoc/bin/python` (see schemas/TOPICS.md)"
    )
    assert generate.recorded_sha256(generate.GENERATED_STUB_PATH) == recorded


def _strip_json_names(message: DescriptorProto) -> None:
    for field in message.field:
        field.ClearField("json_name")
    for nested in message.nested_type:
        _strip_json_names(nested)


@pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None, reason="grpcio-tools not installed")
def test_generated_descriptor_equals_a_fresh_compile(tmp_path: Path) -> None:
    out = generate.compile_descriptor_set(sys.executable, tmp_path / "fds.pb")
    fresh = FileDescriptorSet.FromString(out.read_bytes())
    assert [f.name for f in fresh.file] == [generate.PROTO_NAME]
    compiled = fresh.file[0]
    for message in compiled.message_type:
        _strip_json_names(message)  # protoc adds json_name to descriptor sets, not to generated code
    embedded = FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)
    assert compiled == embedded, "generated code differs from schemas/proto: regenerate (schemas/TOPICS.md)"


def test_generated_module_imports_only_the_protobuf_runtime() -> None:
    source = generate.GENERATED_PATH.read_text(encoding="utf-8")
    imports = re.findall(r"^(?:from|import) (\S+)", source, flags=re.MULTILINE)
    assert imports and all(name.startswith("google.protobuf") for name in imports), imports
    assert "runtime_version" not in source  # protoc >= 26 output refuses protobuf 4.25
    assert "Protobuf Python Version: 4.25" in source
    assert pb.DESCRIPTOR.dependencies == []


def test_generated_module_loads_in_a_fresh_interpreter() -> None:
    code = "from schemas.v1 import handreplay_pb2 as pb; print(pb.Keypoints2D.DESCRIPTOR.full_name)"
    root = Path(S.__file__).resolve().parent.parent
    result = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == S.SCHEMA_KEYPOINTS


def test_every_topic_schema_names_a_message_type() -> None:
    for spec in S.RECORDING_TOPICS.values():
        message_type = MESSAGE_TYPES[spec.schema]
        assert message_type.DESCRIPTOR.full_name == spec.schema
    assert MESSAGE_TYPES[S.SCHEMA_ARRAY] is pb.Array


def test_topics_md_documents_every_topic_and_metadata_record() -> None:
    text = TOPICS_MD.read_text(encoding="utf-8")
    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\| `(/[^`]+)` \| `([^`]+)` \|", text, flags=re.MULTILINE)}
    assert rows == {topic: spec.schema for topic, spec in S.RECORDING_TOPICS.items()} | {
        spec.topic: spec.schema for spec in S.VIEW_TOPIC_TEMPLATES.values()}
    for name in (S.METADATA_RECORDING, S.METADATA_SEQUENCE, S.METADATA_GENERATOR, S.METADATA_EXTRA):
        assert f"`{name}`" in text
    assert "schemas/generate.py --python" in text


def test_skeleton_edges_form_a_tree_over_21_keypoints() -> None:
    assert len(S.KEYPOINT_NAMES) == 21 and len(S.SKELETON_EDGES) == 20
    children = [child for _, child in S.SKELETON_EDGES]
    assert sorted(children) == list(range(1, 21))  # every keypoint but the wrist has one parent
    assert all(parent < child for parent, child in S.SKELETON_EDGES)


@pytest.mark.parametrize("dtype", ["<f4", "<f8", ">f8", "<i8", "|u1"])
def test_array_round_trip(dtype: str) -> None:
    array = (np.arange(24).reshape(2, 3, 4) * 1.5).astype(dtype)
    message = pb.Array.FromString(encode_array(array).SerializeToString())
    back = decode_array(message)
    assert back.shape == (2, 3, 4) and message.dtype == np.dtype(dtype).newbyteorder("<").str
    np.testing.assert_array_equal(back, array)
    assert back.flags.writeable


def test_array_round_trip_keeps_nan_and_empty() -> None:
    nan = np.array([np.nan, -0.0, np.inf])
    np.testing.assert_array_equal(decode_array(encode_array(nan)), nan)
    assert np.signbit(decode_array(encode_array(nan))[1])
    assert decode_array(encode_array(np.zeros((0, 27)))).shape == (0, 27)


def test_array_rejects_bad_messages() -> None:
    with pytest.raises(ValueError, match="needs 24 bytes"):
        decode_array(pb.Array(shape=[2, 3], dtype="<f4", data=b"\0" * 20))
    with pytest.raises(ValueError, match="unsupported"):
        decode_array(pb.Array(shape=[1], dtype="object", data=b""))
    with pytest.raises(ValueError, match="cannot store"):
        encode_array(np.array(["a"]))
