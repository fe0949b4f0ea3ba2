"""The one contract (ragdp_wire/contract.py) against everything derived from it: the .proto's
messages field by field, the HTTP models, the generated docs, and both wire encodings."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf.descriptor import FieldDescriptor as FD
from pydantic import ValidationError

from ragdp_wire import contract as c
from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.wire import (
    WireError,
    field_kinds,
    from_json,
    from_message,
    grpc_fields,
    to_json,
    to_message,
)
from service.schemas import model_for

ROOT = Path(__file__).resolve().parents[1]
SCALARS = {str: {FD.TYPE_STRING}, bool: {FD.TYPE_BOOL},
           int: {FD.TYPE_INT32, FD.TYPE_INT64, FD.TYPE_UINT64, FD.TYPE_UINT32},
           float: {FD.TYPE_DOUBLE, FD.TYPE_FLOAT}}


def _is_repeated(fd) -> bool:
    return getattr(fd, "is_repeated", None) if hasattr(fd, "is_repeated") else \
        fd.label == FD.LABEL_REPEATED


def _check_kind(kind, fd, where: str) -> None:
    """`kind` (contract) and the field descriptor `fd` (proto) describe the same value."""
    if kind.name == "scalar":
        assert fd.type in SCALARS[kind.inner], f"{where}: {kind.inner} vs proto type {fd.type}"
    elif kind.name == "matrix":
        assert fd.message_type.name == "Tensor", where
    elif kind.name == "image":
        assert fd.message_type.name == "Tensor8", where
        assert [(f.name, f.type) for f in fd.message_type.fields] == \
            [("shape", FD.TYPE_INT64), ("data", FD.TYPE_BYTES)], where
    elif kind.name == "list":             # a map's list values: a message with one repeated field
        (only,) = fd.message_type.fields
        assert _is_repeated(only), where
        _check_kind(kind.inner, only, where)
    elif kind.name == "message":
        assert fd.message_type.name == next(n for n, dc in c.MESSAGES.items()
                                            if dc is kind.inner), where
    else:
        raise AssertionError(f"{where}: unexpected {kind}")


@pytest.mark.parametrize("name", sorted(c.MESSAGES))
def test_proto_message_matches_the_contract_field_by_field(name):
    cls, desc = c.MESSAGES[name], pb.DESCRIPTOR.message_types_by_name[name]
    kinds = field_kinds(cls)
    proto_names = {f.name for f in desc.fields if f.containing_oneof is None
                   or f.containing_oneof.name.startswith("_")} | \
        {o.name for o in desc.oneofs if not o.name.startswith("_")}
    assert set(grpc_fields(cls)) == proto_names, f"{name}: contract {grpc_fields(cls)} vs " \
                                                 f"proto {sorted(proto_names)}"
    for field in grpc_fields(cls):
        kind, where = kinds[field], f"{name}.{field}"
        if kind.name == "observation":
            oneof = desc.oneofs_by_name[field]
            assert {f.name: f.message_type.name for f in oneof.fields} == \
                {"flat": "Tensor", "keyed": "KeyedObservation"}, where
            continue
        fd = desc.fields_by_name[field]
        if kind.name == "map":
            entry = fd.message_type
            assert entry.GetOptions().map_entry, where
            _check_kind(kind.inner, entry.fields_by_name["value"], where)
            continue
        if kind.name == "list":
            assert _is_repeated(fd), where
            _check_kind(kind.inner, fd, where)
            continue
        assert not _is_repeated(fd), where
        # an optional contract field is a field with presence (proto3 `optional` or a message)
        assert fd.has_presence == (kind.optional or kind.name in ("matrix", "message")), where
        _check_kind(kind, fd, where)


def test_http_models_have_the_contract_fields():
    for cls in (c.ActRequest, c.ActResponse, c.PolicyInfo, c.PolicyList, c.ErrorBody):
        model = model_for(cls)
        expected = [f.name for f in dataclasses.fields(cls)
                    if f.metadata.get("transport") in (None, "http")]
        assert list(model.model_fields) == expected
        for f in dataclasses.fields(cls):
            if f.name in model.model_fields:
                assert model.model_fields[f.name].description == f.metadata["doc"]


def test_http_request_types_are_strict():
    model = model_for(c.ActRequest)
    obs = [[0.0, 1.0]]
    assert model.model_validate_json('{"observation": [[0, 1]], "leap_ratio": 1}').leap_ratio == 1
    for bad in ('"num_steps": true', '"num_steps": "7"', '"leap_ratio": "0.5"',
                '"seed": 1.5', '"return_chunk": 1', '"sampeler": "x"'):
        with pytest.raises(ValidationError):
            model.model_validate_json(f'{{"observation": {obs}, {bad}}}')


def test_docs_are_generated_from_the_contract():
    r = subprocess.run([sys.executable, "-m", "ragdp_wire.docs", "--check"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def _sample_response() -> c.ActResponse:
    rng = np.random.default_rng(0)
    return c.ActResponse(
        policy="p", actions=rng.normal(size=(8, 7)).astype(np.float32), nfe=5, seed=2**63 + 1,
        sampler="ragdp-ve", base="dpmpp", num_steps=40, leap_ratio=0.875, start="retrieved",
        timing_ms=c.Timing(1.5, 0.25, 3.0, 5.0), batch_size=3, request_id="abc",
        chunk=rng.normal(size=(16, 7)).astype(np.float32),
        retrieval=c.Retrieval(distance=0.5, demo="demo_3", step=7))


def _equal(a, b) -> bool:
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_equal(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and b.dtype == np.float32 and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b and type(a) is type(b)


def test_both_encodings_round_trip_to_equal_objects():
    resp = _sample_response()
    assert _equal(from_message(to_message(resp), c.ActResponse), resp)
    import json
    assert _equal(from_json(json.loads(json.dumps(to_json(resp))), c.ActResponse), resp)
    keyed = c.ActRequest(observation={"a": np.ones((2, 3), np.float32)}, sampler="euler",
                         num_steps=4, seed=0, timeout_ms=10.0)
    back = from_message(to_message(keyed), c.ActRequest)
    assert _equal(back, dataclasses.replace(keyed, timeout_ms=None))   # HTTP-only field
    plain = from_message(to_message(c.ActRequest(observation=np.zeros((2, 3), np.float32))),
                         c.ActRequest)
    assert (plain.policy, plain.sampler, plain.seed, plain.leap_ratio) == (None,) * 4
    # an absent optional message decodes to None, an absent required one is an error
    assert from_message(to_message(dataclasses.replace(resp, retrieval=None, chunk=None)),
                        c.ActResponse).retrieval is None
    with pytest.raises(WireError, match="observation: required"):
        from_message(pb.ActRequest(), c.ActRequest)


def test_image_windows_round_trip_on_both_encodings():
    """uint8 (T_o, C, H, W) windows: gRPC Tensor8 bytes, JSON nested integers; base64 frames
    stay strings over JSON and are refused by the gRPC encoder (the client has no Pillow)."""
    import json
    rng = np.random.default_rng(1)
    win = rng.integers(0, 256, (2, 3, 4, 5), dtype=np.uint8)
    req = c.ActRequest(observation=np.zeros((2, 3), np.float32), images={"cam": win}, seed=1)
    msg = to_message(req)
    assert msg.images["cam"].data == win.tobytes() and list(msg.images["cam"].shape) == \
        [2, 3, 4, 5]
    back = from_message(msg, c.ActRequest).images["cam"]
    assert back.dtype == np.uint8 and np.array_equal(back, win)
    body = json.loads(json.dumps(to_json(req, drop_unset=True)))
    assert body["images"]["cam"] == win.tolist()
    assert np.array_equal(from_json(body, c.ActRequest).images["cam"], win)
    # frames given one by one, as int lists: the same tensor
    listed = c.ActRequest(observation=req.observation, images={"cam": [f.tolist() for f in win]})
    assert to_message(listed).images["cam"] == msg.images["cam"]
    assert from_message(to_message(c.ActRequest(observation=req.observation)),
                        c.ActRequest).images is None
    png = c.ActRequest(observation=req.observation, images={"cam": ["iVBORw0K", win[1]]})
    assert to_json(png)["images"]["cam"] == ["iVBORw0K", win[1].tolist()]
    with pytest.raises(WireError, match="HTTP only"):
        to_message(png)
    for bad, words in [(win.astype(np.float32) / 255, "uint8"), (win[0], r"\(T_o, C, H, W\)"),
                       (win.astype(np.int32) + 200, r"in \[0, 255\]")]:
        with pytest.raises(WireError, match=words):
            to_message(c.ActRequest(observation=req.observation, images={"cam": bad}))
    for shape, data, words in (([2, 3, 4], b"", r"\(T_o, C, H, W\)"),
                               ([2, 3, 4, 5], b"\0" * 10, "needs 120 bytes")):
        m = pb.ActRequest(flat=pb.Tensor(shape=[1, 1], data=[0.0]))
        m.images["cam"].CopyFrom(pb.Tensor8(shape=shape, data=data))
        with pytest.raises(WireError, match=words):
            from_message(m, c.ActRequest)


def test_image_shapes_travel_as_shape_messages():
    info = c.PolicyInfo(
        name="t-p", policy="p", task="t", bundle="b", model="vp", is_default=True,
        observation_keys=["s"], observation_dims={"s": 2}, obs_dim=2, action_dim=2,
        n_obs_steps=2, horizon=8, n_action_steps=4, samplers=["ddim"], max_steps=10, max_nfe=10,
        defaults=c.SamplerDefaults(sampler="ddim", num_steps=10, leap_ratio=0.0, base="ddim",
                                     nfe=10),
        sampler_defaults={}, knowledge_base_entries=0, fingerprint="f",
        image_shapes={"cam": [3, 96, 96]})
    msg = to_message(info)
    assert list(msg.image_shapes["cam"].dims) == [3, 96, 96]
    assert _equal(from_message(msg, c.PolicyInfo), info)
    # an older server's listing without image_shapes still decodes (state-only policies)
    old = {k: v for k, v in to_json(info).items() if k != "image_shapes"}
    assert from_json(old, c.PolicyInfo).image_shapes == {}


def test_tensor_decoding_refuses_impossible_shapes():
    for shape, data, words in (([1] * 40, [0.0], "40 dimensions"), ([2, -3], [], "negative"),
                               ([2**40, 2**40], [0.0], "needs")):
        with pytest.raises(WireError, match=words):
            from_message(pb.ActRequest(flat=pb.Tensor(shape=shape, data=data)), c.ActRequest)


def test_every_code_has_a_description_and_distinct_label():
    assert set(c.CODE_WHEN) == set(c.Code)
    assert len({code.label for code in c.Code}) == len(c.Code)
    assert not c.Code.INTERNAL.retryable and not c.Code.INVALID_ARGUMENT.retryable
    assert c.Code.UNAVAILABLE.retryable and c.Code.RESOURCE_EXHAUSTED.retryable
