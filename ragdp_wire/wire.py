"""Contract objects (ragdp_wire/contract.py) to and from their two wire forms, by field name:

- `to_message(obj, cls)` / `from_message(msg, cls)`: gRPC (protobuf messages of
  ragdp/v1/policy.proto); a `Matrix` is a `Tensor`, an `Observation` the oneof `flat`/`keyed`,
  an `ImageWindow` a `Tensor8` (uint8, (T_o, C, H, W)), a map of lists a map of messages with
  one repeated field (`Shape`), an unset optional field is an absent one.
- `to_json(obj)` / `from_json(data, cls)`: HTTP (JSON-ready dicts; a `Matrix` is a list of rows,
  an `ImageWindow` a list of T_o frames, each C x H x W integers or a base64 PNG / JPEG string).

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
    name: str              # scalar, matrix, observation, image, message, list, map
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
    if tp == c.ImageWindow:
        return Kind("image", optional)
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
    from .v1 import policy_pb2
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


def image_window(v: Any, what: str) -> np.ndarray:
    """An image window given as an array or a list of frames as one uint8 array (T_o, C, H, W);
    base64 frames cannot be (they travel over HTTP only, as they are)."""
    if isinstance(v, (list, tuple)) and any(isinstance(f, str) for f in v):
        raise WireError(f"{what}: a base64 PNG / JPEG frame travels over HTTP only; gRPC "
                        "carries raw uint8 pixels (send the decoded (T_o, C, H, W) array)")
    try:
        a = np.asarray(v)
    except ValueError as e:
        raise WireError(f"{what}: not an array of frames ({e})") from None
    if a.dtype != np.uint8:
        if a.dtype.kind not in "iu" or (a.size and (a.min() < 0 or a.max() > 255)):
            raise WireError(f"{what}: pixels must be uint8 (integers in [0, 255]), got "
                            f"{a.dtype}" + (f" from {a.min()} to {a.max()}"
                                            if a.size and a.dtype.kind in "iuf" else ""))
        a = a.astype(np.uint8)
    if a.ndim != 4:
        raise WireError(f"{what}: an image window is (T_o, C, H, W), got shape {list(a.shape)}")
    return a


def image_to_tensor8(v: Any, what: str = "images"):
    a = np.ascontiguousarray(image_window(v, what))
    return _pb().Tensor8(shape=list(a.shape), data=a.tobytes())


def tensor8_to_array(t, what: str) -> np.ndarray:
    """A `Tensor8` as a read-only uint8 (T_o, C, H, W) array (no copy)."""
    shape = tuple(int(s) for s in t.shape)
    if len(shape) != 4 or any(s < 0 for s in shape):
        raise WireError(f"{what}: an image window is (T_o, C, H, W), got shape {list(shape)}")
    if math.prod(shape) != len(t.data):
        raise WireError(f"{what}: shape {list(shape)} needs {math.prod(shape)} bytes, got "
                        f"{len(t.data)}")
    return np.frombuffer(t.data, dtype=np.uint8).reshape(shape)


def _frames_json(v: Any, what: str) -> list:
    if isinstance(v, (list, tuple)) and any(isinstance(f, str) for f in v):
        return [f if isinstance(f, str) else image_window([f], what)[0].tolist() for f in v]
    return image_window(v, what).tolist()


def _repeated_field(msg: Any) -> str:
    """The one repeated field of a message that carries a list as a map value (Shape)."""
    (f,) = msg.DESCRIPTOR.fields
    return f.name


def _scalar_out(kind: Kind, v: Any) -> Any:
    return kind.inner(v) if kind.inner is not float else float(v)


def _to_pb(kind: Kind, v: Any, field_type=None) -> Any:
    if kind.name == "matrix":
        return array_to_tensor(v)
    if kind.name == "image":
        return image_to_tensor8(v)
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
                elif kind.inner.name == "list":
                    holder = target[key]
                    getattr(holder, _repeated_field(holder)).extend(
                        _scalar_out(kind.inner.inner, e) for e in x)
                elif kind.inner.name == "image":
                    target[key].CopyFrom(image_to_tensor8(x, f"{name}[{key!r}]"))
                else:
                    target[key].CopyFrom(_to_pb(kind.inner, x))
        else:
            setattr(msg, name, _scalar_out(kind, v))
    return msg


def _from_pb(kind: Kind, v: Any, what: str) -> Any:
    if kind.name == "matrix":
        return tensor_to_array(v, what)
    if kind.name == "image":
        return tensor8_to_array(v, what)
    if kind.name == "list":
        return [kind.inner.inner(e) for e in getattr(v, _repeated_field(v))]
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
        if kind.name == "map":          # no presence: an optional map is unset when empty
            v = getattr(msg, name)
            if v or not kind.optional:
                values[name] = {k: _from_pb(kind.inner, x, f"{path}[{k!r}]")
                                for k, x in v.items()}
            continue
        if kind.optional or kind.name in ("matrix", "message"):
            if not msg.HasField(name):
                if kind.optional:
                    continue
                raise WireError(f"{path}: required")
        v = getattr(msg, name)
        if kind.name == "list":
            values[name] = [_from_pb(kind.inner, x, f"{path}[{i}]") for i, x in enumerate(v)]
        else:
            values[name] = _from_pb(kind, v, path)
    return cls(**values)


# -- JSON -------------------------------------------------------------------------------------
def _json_value(kind: Kind, v: Any) -> Any:
    if v is None:
        return None
    if kind.name == "matrix":
        return np.asarray(v, dtype=np.float32).tolist()
    if kind.name == "image":
        return _frames_json(v, "images")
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
    if kind.name == "image":            # base64 frames stay strings (decoded by the server)
        if isinstance(v, list) and any(isinstance(f, str) for f in v):
            return [f if isinstance(f, str) else image_window([f], what)[0] for f in v]
        return image_window(v, what)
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
