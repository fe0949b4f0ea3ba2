from collections.abc import Iterable as _Iterable
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar

from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from google.protobuf.internal import containers as _containers

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("shape", "data")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, shape: _Iterable[int] | None = ..., data: _Iterable[float] | None = ...) -> None: ...

class KeyedObservation(_message.Message):
    __slots__ = ("keys",)
    class KeysEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: str | None = ..., value: Tensor | _Mapping | None = ...) -> None: ...
    KEYS_FIELD_NUMBER: _ClassVar[int]
    keys: _containers.MessageMap[str, Tensor]
    def __init__(self, keys: _Mapping[str, Tensor] | None = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("policy", "flat", "keyed", "sampler", "num_steps", "leap_ratio", "base", "seed", "return_chunk")
    POLICY_FIELD_NUMBER: _ClassVar[int]
    FLAT_FIELD_NUMBER: _ClassVar[int]
    KEYED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    LEAP_RATIO_FIELD_NUMBER: _ClassVar[int]
    BASE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    RETURN_CHUNK_FIELD_NUMBER: _ClassVar[int]
    policy: str
    flat: Tensor
    keyed: KeyedObservation
    sampler: str
    num_steps: int
    leap_ratio: float
    base: str
    seed: int
    return_chunk: bool
    def __init__(self, policy: str | None = ..., flat: Tensor | _Mapping | None = ..., keyed: KeyedObservation | _Mapping | None = ..., sampler: str | None = ..., num_steps: int | None = ..., leap_ratio: float | None = ..., base: str | None = ..., seed: int | None = ..., return_chunk: bool | None = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue", "retrieve", "denoise", "total")
    QUEUE_FIELD_NUMBER: _ClassVar[int]
    RETRIEVE_FIELD_NUMBER: _ClassVar[int]
    DENOISE_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    queue: float
    retrieve: float
    denoise: float
    total: float
    def __init__(self, queue: float | None = ..., retrieve: float | None = ..., denoise: float | None = ..., total: float | None = ...) -> None: ...

class Retrieval(_message.Message):
    __slots__ = ("distance", "demo", "step")
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    DEMO_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    distance: float
    demo: str
    step: int
    def __init__(self, distance: float | None = ..., demo: str | None = ..., step: int | None = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("policy", "actions", "chunk", "nfe", "seed", "sampler", "base", "num_steps", "leap_ratio", "timing_ms", "retrieval", "batch_size", "start", "request_id")
    POLICY_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    NFE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    BASE_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    LEAP_RATIO_FIELD_NUMBER: _ClassVar[int]
    TIMING_MS_FIELD_NUMBER: _ClassVar[int]
    RETRIEVAL_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    policy: str
    actions: Tensor
    chunk: Tensor
    nfe: int
    seed: int
    sampler: str
    base: str
    num_steps: int
    leap_ratio: float
    timing_ms: Timing
    retrieval: Retrieval
    batch_size: int
    start: str
    request_id: str
    def __init__(self, policy: str | None = ..., actions: Tensor | _Mapping | None = ..., chunk: Tensor | _Mapping | None = ..., nfe: int | None = ..., seed: int | None = ..., sampler: str | None = ..., base: str | None = ..., num_steps: int | None = ..., leap_ratio: float | None = ..., timing_ms: Timing | _Mapping | None = ..., retrieval: Retrieval | _Mapping | None = ..., batch_size: int | None = ..., start: str | None = ..., request_id: str | None = ...) -> None: ...

class ListPoliciesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SamplerDefaults(_message.Message):
    __slots__ = ("sampler", "num_steps", "leap_ratio", "base", "nfe")
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    LEAP_RATIO_FIELD_NUMBER: _ClassVar[int]
    BASE_FIELD_NUMBER: _ClassVar[int]
    NFE_FIELD_NUMBER: _ClassVar[int]
    sampler: str
    num_steps: int
    leap_ratio: float
    base: str
    nfe: int
    def __init__(self, sampler: str | None = ..., num_steps: int | None = ..., leap_ratio: float | None = ..., base: str | None = ..., nfe: int | None = ...) -> None: ...

class PolicyInfo(_message.Message):
    __slots__ = ("name", "task", "model", "observation_keys", "observation_dims", "obs_dim", "action_dim", "n_obs_steps", "horizon", "n_action_steps", "samplers", "max_steps", "defaults", "knowledge_base_entries", "bundle", "fingerprint", "policy", "is_default", "max_nfe", "sampler_defaults")
    class ObservationDimsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: str | None = ..., value: int | None = ...) -> None: ...
    class SamplerDefaultsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: SamplerDefaults
        def __init__(self, key: str | None = ..., value: SamplerDefaults | _Mapping | None = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_KEYS_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_DIMS_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    N_OBS_STEPS_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    N_ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    SAMPLERS_FIELD_NUMBER: _ClassVar[int]
    MAX_STEPS_FIELD_NUMBER: _ClassVar[int]
    DEFAULTS_FIELD_NUMBER: _ClassVar[int]
    KNOWLEDGE_BASE_ENTRIES_FIELD_NUMBER: _ClassVar[int]
    BUNDLE_FIELD_NUMBER: _ClassVar[int]
    FINGERPRINT_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    IS_DEFAULT_FIELD_NUMBER: _ClassVar[int]
    MAX_NFE_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_DEFAULTS_FIELD_NUMBER: _ClassVar[int]
    name: str
    task: str
    model: str
    observation_keys: _containers.RepeatedScalarFieldContainer[str]
    observation_dims: _containers.ScalarMap[str, int]
    obs_dim: int
    action_dim: int
    n_obs_steps: int
    horizon: int
    n_action_steps: int
    samplers: _containers.RepeatedScalarFieldContainer[str]
    max_steps: int
    defaults: SamplerDefaults
    knowledge_base_entries: int
    bundle: str
    fingerprint: str
    policy: str
    is_default: bool
    max_nfe: int
    sampler_defaults: _containers.MessageMap[str, SamplerDefaults]
    def __init__(self, name: str | None = ..., task: str | None = ..., model: str | None = ..., observation_keys: _Iterable[str] | None = ..., observation_dims: _Mapping[str, int] | None = ..., obs_dim: int | None = ..., action_dim: int | None = ..., n_obs_steps: int | None = ..., horizon: int | None = ..., n_action_steps: int | None = ..., samplers: _Iterable[str] | None = ..., max_steps: int | None = ..., defaults: SamplerDefaults | _Mapping | None = ..., knowledge_base_entries: int | None = ..., bundle: str | None = ..., fingerprint: str | None = ..., policy: str | None = ..., is_default: bool | None = ..., max_nfe: int | None = ..., sampler_defaults: _Mapping[str, SamplerDefaults] | None = ...) -> None: ...

class ListPoliciesResponse(_message.Message):
    __slots__ = ("policies",)
    POLICIES_FIELD_NUMBER: _ClassVar[int]
    policies: _containers.RepeatedCompositeFieldContainer[PolicyInfo]
    def __init__(self, policies: _Iterable[PolicyInfo | _Mapping] | None = ...) -> None: ...
