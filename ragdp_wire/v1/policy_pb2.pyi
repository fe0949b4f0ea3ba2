from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("shape", "data")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., data: _Optional[_Iterable[float]] = ...) -> None: ...

class Tensor8(_message.Message):
    __slots__ = ("shape", "data")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Shape(_message.Message):
    __slots__ = ("dims",)
    DIMS_FIELD_NUMBER: _ClassVar[int]
    dims: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, dims: _Optional[_Iterable[int]] = ...) -> None: ...

class KeyedObservation(_message.Message):
    __slots__ = ("keys",)
    class KeysEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    KEYS_FIELD_NUMBER: _ClassVar[int]
    keys: _containers.MessageMap[str, Tensor]
    def __init__(self, keys: _Optional[_Mapping[str, Tensor]] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("policy", "flat", "keyed", "sampler", "num_steps", "leap_ratio", "base", "seed", "return_chunk", "start_sigma", "retrieval_k", "session", "reset", "images", "committed", "executed_steps")
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor8
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor8, _Mapping]] = ...) -> None: ...
    POLICY_FIELD_NUMBER: _ClassVar[int]
    FLAT_FIELD_NUMBER: _ClassVar[int]
    KEYED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    LEAP_RATIO_FIELD_NUMBER: _ClassVar[int]
    BASE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    RETURN_CHUNK_FIELD_NUMBER: _ClassVar[int]
    START_SIGMA_FIELD_NUMBER: _ClassVar[int]
    RETRIEVAL_K_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    COMMITTED_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_STEPS_FIELD_NUMBER: _ClassVar[int]
    policy: str
    flat: Tensor
    keyed: KeyedObservation
    sampler: str
    num_steps: int
    leap_ratio: float
    base: str
    seed: int
    return_chunk: bool
    start_sigma: float
    retrieval_k: int
    session: str
    reset: bool
    images: _containers.MessageMap[str, Tensor8]
    committed: Tensor
    executed_steps: int
    def __init__(self, policy: _Optional[str] = ..., flat: _Optional[_Union[Tensor, _Mapping]] = ..., keyed: _Optional[_Union[KeyedObservation, _Mapping]] = ..., sampler: _Optional[str] = ..., num_steps: _Optional[int] = ..., leap_ratio: _Optional[float] = ..., base: _Optional[str] = ..., seed: _Optional[int] = ..., return_chunk: _Optional[bool] = ..., start_sigma: _Optional[float] = ..., retrieval_k: _Optional[int] = ..., session: _Optional[str] = ..., reset: _Optional[bool] = ..., images: _Optional[_Mapping[str, Tensor8]] = ..., committed: _Optional[_Union[Tensor, _Mapping]] = ..., executed_steps: _Optional[int] = ...) -> None: ...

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
    def __init__(self, queue: _Optional[float] = ..., retrieve: _Optional[float] = ..., denoise: _Optional[float] = ..., total: _Optional[float] = ...) -> None: ...

class Retrieval(_message.Message):
    __slots__ = ("distance", "demo", "step")
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    DEMO_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    distance: float
    demo: str
    step: int
    def __init__(self, distance: _Optional[float] = ..., demo: _Optional[str] = ..., step: _Optional[int] = ...) -> None: ...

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
    def __init__(self, policy: _Optional[str] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ..., chunk: _Optional[_Union[Tensor, _Mapping]] = ..., nfe: _Optional[int] = ..., seed: _Optional[int] = ..., sampler: _Optional[str] = ..., base: _Optional[str] = ..., num_steps: _Optional[int] = ..., leap_ratio: _Optional[float] = ..., timing_ms: _Optional[_Union[Timing, _Mapping]] = ..., retrieval: _Optional[_Union[Retrieval, _Mapping]] = ..., batch_size: _Optional[int] = ..., start: _Optional[str] = ..., request_id: _Optional[str] = ...) -> None: ...

class ListPoliciesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SamplerDefaults(_message.Message):
    __slots__ = ("sampler", "num_steps", "leap_ratio", "base", "nfe", "start_sigma", "retrieval_k")
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    LEAP_RATIO_FIELD_NUMBER: _ClassVar[int]
    BASE_FIELD_NUMBER: _ClassVar[int]
    NFE_FIELD_NUMBER: _ClassVar[int]
    START_SIGMA_FIELD_NUMBER: _ClassVar[int]
    RETRIEVAL_K_FIELD_NUMBER: _ClassVar[int]
    sampler: str
    num_steps: int
    leap_ratio: float
    base: str
    nfe: int
    start_sigma: float
    retrieval_k: int
    def __init__(self, sampler: _Optional[str] = ..., num_steps: _Optional[int] = ..., leap_ratio: _Optional[float] = ..., base: _Optional[str] = ..., nfe: _Optional[int] = ..., start_sigma: _Optional[float] = ..., retrieval_k: _Optional[int] = ...) -> None: ...

class PolicyInfo(_message.Message):
    __slots__ = ("name", "task", "model", "observation_keys", "observation_dims", "obs_dim", "action_dim", "n_obs_steps", "horizon", "n_action_steps", "samplers", "max_steps", "defaults", "knowledge_base_entries", "bundle", "fingerprint", "policy", "is_default", "max_nfe", "sampler_defaults", "image_shapes", "engine", "max_committed")
    class ObservationDimsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class SamplerDefaultsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: SamplerDefaults
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[SamplerDefaults, _Mapping]] = ...) -> None: ...
    class ImageShapesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Shape
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Shape, _Mapping]] = ...) -> None: ...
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
    IMAGE_SHAPES_FIELD_NUMBER: _ClassVar[int]
    ENGINE_FIELD_NUMBER: _ClassVar[int]
    MAX_COMMITTED_FIELD_NUMBER: _ClassVar[int]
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
    image_shapes: _containers.MessageMap[str, Shape]
    engine: str
    max_committed: int
    def __init__(self, name: _Optional[str] = ..., task: _Optional[str] = ..., model: _Optional[str] = ..., observation_keys: _Optional[_Iterable[str]] = ..., observation_dims: _Optional[_Mapping[str, int]] = ..., obs_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., n_obs_steps: _Optional[int] = ..., horizon: _Optional[int] = ..., n_action_steps: _Optional[int] = ..., samplers: _Optional[_Iterable[str]] = ..., max_steps: _Optional[int] = ..., defaults: _Optional[_Union[SamplerDefaults, _Mapping]] = ..., knowledge_base_entries: _Optional[int] = ..., bundle: _Optional[str] = ..., fingerprint: _Optional[str] = ..., policy: _Optional[str] = ..., is_default: _Optional[bool] = ..., max_nfe: _Optional[int] = ..., sampler_defaults: _Optional[_Mapping[str, SamplerDefaults]] = ..., image_shapes: _Optional[_Mapping[str, Shape]] = ..., engine: _Optional[str] = ..., max_committed: _Optional[int] = ...) -> None: ...

class ListPoliciesResponse(_message.Message):
    __slots__ = ("policies",)
    POLICIES_FIELD_NUMBER: _ClassVar[int]
    policies: _containers.RepeatedCompositeFieldContainer[PolicyInfo]
    def __init__(self, policies: _Optional[_Iterable[_Union[PolicyInfo, _Mapping]]] = ...) -> None: ...
