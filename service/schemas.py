"""The HTTP bodies as pydantic models, built from the contract's dataclasses
(ragdp_wire/contract.py): same fields, same docs, strict types (no `true` or `"7"` for a number),
unknown fields refused, and the contract's bounds in the OpenAPI schema.

Validation stops at a list's or an object's first bad element (pydantic's `fail_fast`), so a
body of a million bad values costs one error, not a million (building them took 2-3 s of the
event loop per request, and 281 MB), and at most `MAX_ERRORS` are reported."""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Annotated, Any, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from ragdp.sampling import BASE_SAMPLERS, SAMPLER_NAMES
from ragdp_wire import contract as c

from .errors import Code

# The contract's bounds as JSON Schema keywords: shown in the OpenAPI schema, checked by the
# one validation path (service/requests.py) so that both transports give the same message.
BOUNDS = {"ge": "minimum", "gt": "exclusiveMinimum", "lt": "exclusiveMaximum",
          "le": "maximum", "min_length": "minLength"}
# The names a request's string settings may take, in the schema; the server checks them per
# policy (ragdp.sampling), naming that policy's own choices.
ENUMS = {"sampler": [*SAMPLER_NAMES, None], "base": [*BASE_SAMPLERS, None]}



def _map_type(tp: Any, transport: str) -> Any:
    """`tp` with every contract dataclass replaced by its pydantic model."""
    if dataclasses.is_dataclass(tp):
        return model_for(tp, transport)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        mapped = tuple(_map_type(a, transport) for a in args)
        return Union[mapped]  # noqa: UP007 - a runtime-built union
    if origin is list:
        return Annotated[list[_map_type(args[0], transport)], FAIL_FAST]
    if origin is dict:
        return Annotated[dict[args[0], _map_type(args[1], transport)], FAIL_FAST]
    return tp


FAIL_FAST = Field(fail_fast=True)
"""A list's or object's validation ends at its first bad element."""
MAX_ERRORS = 6
"""Validation errors named in a refusal's detail; the rest are counted."""


@functools.cache
def model_for(cls: type, transport: str = "http") -> type[BaseModel]:
    """The strict pydantic model of a contract dataclass (fields of other transports left out)."""
    hints = typing.get_type_hints(cls)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.metadata.get("transport") not in (None, transport):
            continue
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        bounds = {js: f.metadata[k] for k, js in BOUNDS.items() if k in f.metadata}
        if f.name in ENUMS and issubclass(cls, c.SamplingRequest):
            bounds["enum"] = ENUMS[f.name]
        default = {"default_factory": f.default_factory} \
            if f.default_factory is not dataclasses.MISSING else \
            {"default": ... if required else f.default}
        fields[f.name] = (_map_type(hints[f.name], transport),
                          Field(**default, description=f.metadata.get("doc"),
                                json_schema_extra=bounds or None))
    return create_model(cls.__name__, __config__=ConfigDict(strict=True, extra="forbid"),
                        **fields)


ActRequestModel = model_for(c.ActRequest)
ActResponseModel = model_for(c.ActResponse)
PolicyListModel = model_for(c.PolicyList)
ErrorModel = model_for(c.ErrorBody)
AddDemonstrationsModel = model_for(c.AddDemonstrations)
KnowledgeBaseUpdateModel = model_for(c.KnowledgeBaseUpdate)


def validation_error(e: ValidationError, needs: str = "observation") -> tuple[Code, str]:
    # the inputs stay out (an error's input is the client's value, converted whole)
    errors = e.errors(include_url=False, include_input=False)
    bad_json = next((x for x in errors if x.get("type") == "json_invalid"), None)
    if bad_json is not None:
        return Code.MALFORMED_JSON, \
            f"malformed JSON body: {bad_json.get('ctx', {}).get('error', bad_json.get('msg'))}"
    if any(x.get("type") == "model_type" and not x.get("loc") for x in errors):
        return Code.INVALID_ARGUMENT, f"body: must be a JSON object with `{needs}`"
    parts = []
    for x in errors[:MAX_ERRORS]:
        loc = ".".join(_clip(str(p)) for p in x.get("loc", ()))   # keys are client text
        parts.append(f"{loc or 'body'}: {x.get('msg')}")
    more = f" (+{len(errors) - MAX_ERRORS} more)" if len(errors) > MAX_ERRORS else ""
    return Code.INVALID_ARGUMENT, "; ".join(parts) + more


def _clip(text: str, limit: int = 64) -> str:
    return text if len(text) <= limit else f"{text[:limit]}..."
