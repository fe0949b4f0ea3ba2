"""Contract objects (proto/contract.py) to and from their two wire forms, by field name:

- `to_message(obj, cls)` / `from_message(msg, cls)`: gRPC (protobuf messages of
  ragdp/v1/policy.proto); a `Matrix` is a `Tensor`, an `Observation` the oneof `flat`/`keyed`,
  an unset optional field is an absent one.
- `to_json(obj)` / `from_json(data, cls)`: HTTP (JSON-ready dicts; a `Matrix` is a list of rows).

Decoded matrices are float32 numpy arrays on both paths, so one answer decodes to equal objects
whichever transport carried it. Needs numpy and protobuf only.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from typing import Any, Union

import numpy as np

from . import contract as c

MAX_TENSOR_DIMS = 8


class WireError(ValueError):
    """A message that does not decode into the contract; the message names the field."""


# -- field kinds ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Kind:
    name: str              # scalar, matrix, observation, message, list, map
    optional: bool
    inner: Any = None      # the scalar type, the dataclass, or the element's Kind


def _kind(tp: Any) -> Kind:
    optional = False
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType) and tp != c.Observation:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            optional, tp = True, args[0]
            origin = typing.get_origin(tp)
    if tp == c.Matrix:
        return Kind("matrix", optional)
    if tp == c.Observation:
        return Kind("observation", optional)
    if dataclasses.is_dataclass(tp):
        return Kind("message", optional, tp)
    if origin is list:
        return Kind("list", optional, _kind(typing.get_args(tp)[0]))
    if origin is dict:
        return Kind("map", optional, _kind(typing.get_args(tp)[1]))
    if tp in (str, int, float, bool):
        return Kind("scalar", optional, tp)
    raise TypeError(f"no wire form for {tp!r}")


@functools.cache
def field_kinds(cls: type) -> dict[str, Kind]:
    """Each contract field's kind, in declaration order."""
    hints = typing.get_type_hints(cls)
    return {f.name: _kind(hints[f.name]) for f in dataclasses.fields(cls)}


@functools.cache
def transports(cls: type) -> dict[str, str | None]:
    return {f.name: f.metadata.get("transport") for f in dataclasses.fields(cls)}


def grpc_fields(cls: type) -> list[str]:
    return [n for n, t in transports(cls).items() if t in (None, "grpc")]


# -- protobuf ---------------------------------------------------------------------------------
def _pb():
    from .ragdp.v1 import policy_pb2
    return policy_pb2


def array_to_tensor(a: Any):
    a = np.ascontiguousarray(a, dtype=np.float32)
    return _pb().Tensor(shape=list(a.shape), data=a.ravel())


def tensor_to_array(t, what: str) -> np.ndarray:
    shape = tuple(int(s) for s in t.shape)
    if len(shape) > MAX_TENSOR_DIMS:
        raise WireError(f"{what}: {len(shape)} dimensions, at most {MAX_TENSOR_DIMS} allowed")
    if any(s < 0 for s in shape):
        raise WireError(f"{what}: negative dimension in shape {list(shape)}")
    if math.prod(shape) != len(t.data):
        raise WireError(f"{what}: shape {list(shape)} needs {math.prod(shape)} values, "
                        f"got {len(t.data)}")
    return np.asarray(t.data, dtype=np.float32).reshape(shape)


def _scalar_out(kind: Kind, v: Any) -> Any:
    return kind.inner(v) if kind.inner is not float else float(v)


def _to_pb(kind: Kind, v: Any, field_type=None) -> Any:
    if kind.name == "matrix":
        return array_to_tensor(v)
    if kind.name == "message":
        return to_message(v, getattr(_pb(), _message_name(kind.inner)))
    if kind.name == "scalar":
        return _scalar_out(kind, v)
    raise TypeError(kind)


def _message_name(cls: type) -> str:
    return next(name for name, dc in c.MESSAGES.items() if dc is cls)


def to_message(obj: Any, msg_cls: Any = None) -> Any:
    """A contract object as its protobuf message (fields of other transports are left out)."""
    cls = type(obj)
    msg = (msg_cls or getattr(_pb(), _message_name(cls)))()
    kinds = field_kinds(cls)
    for name in grpc_fields(cls):
        kind, v = kinds[name], getattr(obj, name)
        if v is None:
            continue
        if kind.name == "observation":
            if isinstance(v, dict):
                for key, m in v.items():
                    msg.keyed.keys[key].CopyFrom(array_to_tensor(m))
            else:
                msg.flat.CopyFrom(array_to_tensor(v))
        elif kind.name in ("matrix", "message"):
            getattr(msg, name).CopyFrom(_to_pb(kind, v))
        elif kind.name == "list":
            target = getattr(msg, name)
            if kind.inner.name == "scalar":
                target.extend(_scalar_out(kind.inner, x) for x in v)
            else:
                target.extend(_to_pb(kind.inner, x) for x in v)
        elif kind.name == "map":
            target = getattr(msg, name)
            for key, x in v.items():
                if kind.inner.name == "scalar":
                    target[key] = _scalar_out(kind.inner, x)
                else:
                    target[key].CopyFrom(_to_pb(kind.inner, x))
        else:
            setattr(msg, name, _scalar_out(kind, v))
    return msg


def _from_pb(kind: Kind, v: Any, what: str) -> Any:
    if kind.name == "matrix":
        return tensor_to_array(v, what)
    if kind.name == "message":
        return from_message(v, kind.inner, what)
    return kind.inner(v)


def from_message(msg: Any, cls: type, what: str = "") -> Any:
    """A protobuf message as the contract object `cls`; raises WireError naming a bad field."""
    kinds = field_kinds(cls)
    values: dict[str, Any] = {}
    for name in grpc_fields(cls):
        kind, path = kinds[name], f"{what}.{name}" if what else name
        if kind.name == "observation":
            form = msg.WhichOneof(name)
            if form == "flat":
                values[name] = tensor_to_array(msg.flat, f"{path}.flat")
            elif form == "keyed":
                values[name] = {k: tensor_to_array(t, f"{path}.keyed[{k!r}]")
                                for k, t in msg.keyed.keys.items()}
            elif not kind.optional:
                raise WireError(f"{path}: required (set `flat` or `keyed`)")
            continue
        if kind.optional or kind.name in ("matrix", "message"):
            if not msg.HasField(name):
                if kind.optional:
                    continue
                raise WireError(f"{path}: required")
        v = getattr(msg, name)
        if kind.name == "list":
            values[name] = [_from_pb(kind.inner, x, f"{path}[{i}]") for i, x in enumerate(v)]
        elif kind.name == "map":
            values[name] = {k: _from_pb(kind.inner, x, f"{path}[{k!r}]") for k, x in v.items()}
        else:
            values[name] = _from_pb(kind, v, path)
    return cls(**values)


# -- JSON -------------------------------------------------------------------------------------
def _json_value(kind: Kind, v: Any) -> Any:
    if v is None:
        return None
    if kind.name == "matrix":
        return np.asarray(v, dtype=np.float32).tolist()
    if kind.name == "observation":
        if isinstance(v, dict):
            return {k: np.asarray(m, dtype=np.float32).tolist() for k, m in v.items()}
        return np.asarray(v, dtype=np.float32).tolist()
    if kind.name == "message":
        return to_json(v)
    if kind.name == "list":
        return [_json_value(kind.inner, x) for x in v]
    if kind.name == "map":
        return {k: _json_value(kind.inner, x) for k, x in v.items()}
    return v


def to_json(obj: Any, drop_unset: bool = False) -> dict[str, Any]:
    """A contract object as a JSON-ready dict (`drop_unset`: leave out None fields)."""
    out = {}
    for name, kind in field_kinds(type(obj)).items():
        if transports(type(obj))[name] == "grpc":
            continue
        v = getattr(obj, name)
        if v is None and drop_unset:
            continue
        out[name] = _json_value(kind, v)
    return out


def _from_json_value(kind: Kind, v: Any, what: str) -> Any:
    if v is None:
        if kind.optional:
            return None
        raise WireError(f"{what}: required")
    if kind.name == "matrix":
        return np.asarray(v, dtype=np.float32)
    if kind.name == "observation":
        if isinstance(v, dict):
            return {k: np.asarray(m, dtype=np.float32) for k, m in v.items()}
        return np.asarray(v, dtype=np.float32)
    if kind.name == "message":
        return from_json(v, kind.inner, what)
    if kind.name == "list":
        return [_from_json_value(kind.inner, x, f"{what}[{i}]") for i, x in enumerate(v)]
    if kind.name == "map":
        return {k: _from_json_value(kind.inner, x, f"{what}[{k!r}]") for k, x in v.items()}
    return kind.inner(v)


def from_json(data: dict[str, Any], cls: type, what: str = "") -> Any:
    """A decoded JSON object as the contract object `cls` (unknown keys are ignored, so a
    newer server's extra fields do not break an older client)."""
    if not isinstance(data, dict):
        raise WireError(f"{what or cls.__name__}: expected an object")
    values = {}
    for name, kind in field_kinds(cls).items():
        if transports(cls)[name] == "grpc":
            continue
        path = f"{what}.{name}" if what else name
        if name not in data:
            if kind.optional or _has_default(cls, name):
                continue
            raise WireError(f"{path}: required")
        values[name] = _from_json_value(kind, data[name], path)
    return cls(**values)


@functools.cache
def _defaults(cls: type) -> frozenset[str]:
    return frozenset(f.name for f in dataclasses.fields(cls)
                     if f.default is not dataclasses.MISSING
                     or f.default_factory is not dataclasses.MISSING)


def _has_default(cls: type, name: str) -> bool:
    return name in _defaults(cls)
