"""The wire contract of the ragdp policy server, defined once.

Every message that crosses the wire is a dataclass here: the server's HTTP models (and so the
OpenAPI schema), its gRPC encoding, both clients' decoding and docs/api.md are derived from
these definitions (`service.schemas`, `ragdp_wire.wire`, `python -m ragdp_wire.docs`), and
tests/test_contract.py proves field by field that `ragdp/v1/policy.proto` says the same.

This module imports only the standard library, so the robot-side client (`ragdp_client`)
carries it without pydantic, torch or anything else.

In Python objects a `Matrix` is a float32 numpy array; on HTTP it is a list of rows of numbers,
on gRPC a `Tensor` (shape + packed float32 data). Field metadata: `doc` (the description),
validation bounds (`ge`, `gt`, `lt`, `min_length`) that the HTTP schema enforces and the server
checks for both transports, and `transport` for a field only one transport has.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import typing
from dataclasses import dataclass, field
from typing import Any

Matrix = list[list[float]]
"""A T x D float32 array, row-major."""

Observation = Matrix | dict[str, Matrix]
"""The last T_o observations: one T_o x obs_dim matrix in the policy's key order, or one
T_o x dim matrix per observation key."""

Frame = str | list[list[list[int]]]
"""One camera frame: C x H x W integers in [0, 255] (channel first, as LeRobot's image
features), or over HTTP a base64 PNG or JPEG string (optionally a `data:image/...;base64,` URL)."""

ImageWindow = list[Frame]
"""The last T_o frames of one camera, oldest first. In Python objects also a uint8 numpy array
(T_o, C, H, W); on gRPC a `Tensor8` of that shape (raw uint8 pixels, never PNG/JPEG)."""

SEED_LIMIT = 1 << 64            # seeds are uint64
MAX_RETRIEVAL_K = 64            # nearest chunks one request may blend
API_VERSION = "ragdp.v1"
# The server's default image limits (RAGDP_MAX_IMAGE_PIXELS, RAGDP_MAX_IMAGE_BYTES)
MAX_IMAGE_PIXELS = 1 << 20      # H x W of one frame
MAX_IMAGE_BYTES = 1 << 20       # one base64 frame's PNG / JPEG bytes (after base64 decoding)


def meta(doc: str, **extra: Any) -> dict[str, Any]:
    return {"doc": doc, **extra}


def opt(doc: str, **extra: Any) -> Any:
    """An optional field (None = unset: the server's default applies)."""
    return field(default=None, metadata=meta(doc, **extra))


# -- sampling ---------------------------------------------------------------------------------
@dataclass(kw_only=True)
class SamplingRequest:
    """How a chunk is sampled: the one definition of a request's sampling settings, their
    bounds and their defaults (unset: the policy's, `defaults` / `sampler_defaults` in the
    listing). `ActRequest` carries these fields (flat, on both transports) and the listing's
    `SamplerDefaults` resolves them; the server's batching key, a gRPC stream's inherited
    settings, a run's resume check, the rollout tools, `RemotePolicy`, `Policy.plan` and every
    command line's sampling flags (`add_sampling_arguments`) take them from here, so a new
    sampling setting is a field here and the code that uses it."""
    sampler: str | None = opt("The sampler (`samplers` in the listing); unset: the policy's "
                              "default request (`defaults`).", min_length=1)
    num_steps: int | None = opt("T of the sampler's schedule; unset: `sampler_defaults`.",
                                ge=1)
    leap_ratio: float | None = opt("r in [0, 1), ragdp-vp and ragdp-ve only.", ge=0.0, lt=1.0)
    base: str | None = opt("The solver a ragdp sampler runs (e.g. dpmpp, ddpm).", min_length=1)
    start_sigma: float | None = opt("ragdp-sde / ragdp-warm: the noise level the start chunk "
                                    "is noised to before the last num_steps steps.", gt=0.0)
    retrieval_k: int | None = opt("ragdp samplers: how many nearest chunks are averaged "
                                  "(weighted by distance) into the start chunk.", ge=1,
                                  le=MAX_RETRIEVAL_K)

    @property
    def sampling(self) -> SamplingRequest:
        """These settings alone (of an ActRequest or SamplerDefaults: without the rest)."""
        return SamplingRequest(**{n: getattr(self, n) for n in SAMPLING_FIELDS})

    def as_dict(self) -> dict[str, Any]:
        return {n: getattr(self, n) for n in SAMPLING_FIELDS}

    def key(self) -> tuple:
        """Hashable: requests with equal keys sample alike."""
        return tuple(getattr(self, n) for n in SAMPLING_FIELDS)

    def check(self) -> None:
        """The contract's bounds (a ValueError naming the field); what a policy's model
        allows besides is ragdp.sampling's to say."""
        for f in dataclasses.fields(SamplingRequest):
            problem = bound_problem(f, getattr(self, f.name))
            if problem:
                raise ValueError(problem)

    def filled(self, defaults: SamplerDefaults) -> SamplingRequest:
        """Every unset setting from `defaults` (a listing's resolved request for this sampler:
        `sampler_defaults[sampler]`, or `defaults` when no sampler is asked for)."""
        return SamplingRequest(**{n: getattr(defaults, n) if getattr(self, n) is None
                                  else getattr(self, n) for n in SAMPLING_FIELDS})


SAMPLING_FIELDS = tuple(f.name for f in dataclasses.fields(SamplingRequest))
"""SamplingRequest's fields, in order: the one list, read off the dataclass."""


def bound_problem(f: dataclasses.Field, value: Any, narrower: dict[str, Any] | None = None,
                  where: str = "") -> str | None:
    """What is wrong with `value` for the contract field `f` (a finite number within its
    metadata bounds, a string of its minimum length), or None: the one bounds check of a
    field. `narrower`: bounds that replace the contract's (a model's range: ragdp.sampling
    check_bounds), `where` says whose they are in the message ("for this VP model")."""
    if value is None:
        return None
    md, name = dict(f.metadata), f.name
    for pair in (("ge", "gt"), ("lt", "le")):        # a narrower side replaces the contract's
        if narrower and any(k in narrower for k in pair):
            for k in pair:
                md.pop(k, None)
    md.update(narrower or {})
    if "min_length" in md and len(value) < md["min_length"]:
        return f"{name}: must not be empty (leave it out for the default)"
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return None
    lo, hi = md.get("ge", md.get("gt")), md.get("lt", md.get("le"))
    if lo is not None and hi is not None:
        rule = (f"in {'[' if 'ge' in md else '('}{lo:g}, {hi:g}{')' if 'lt' in md else ']'}")
    elif lo is not None:
        rule = f"{'>=' if 'ge' in md else '>'} {lo:g}"
    elif hi is not None:
        rule = f"{'<' if 'lt' in md else '<='} {hi:g}"
    else:
        rule = "a finite number"
    ok = math.isfinite(value) and (lo is None or (value >= lo if "ge" in md else value > lo)) \
        and (hi is None or (value < hi if "lt" in md else value <= hi))
    return None if ok else f"{name} must be {rule}{where}, got {value}"


def field_of(cls: type, name: str) -> dataclasses.Field:
    """The contract field `name` of `cls` (for bound_problem)."""
    return next(f for f in dataclasses.fields(cls) if f.name == name)


def add_sampling_arguments(parser: Any) -> None:
    """The sampling flags of a command line (`--sampler`, `--num-steps`, ...), one per
    SamplingRequest field, with its doc as help; `sampling_from_args` reads them back."""
    hints = typing.get_type_hints(SamplingRequest)
    for f in dataclasses.fields(SamplingRequest):
        kind = next(a for a in typing.get_args(hints[f.name]) if a is not type(None))
        parser.add_argument("--" + f.name.replace("_", "-"), type=kind, default=None,
                            help=f.metadata["doc"].replace("%", "%%"))


def sampling_argv(request: SamplingRequest) -> list[str]:
    """The command-line flags that ask for `request`'s set settings (`add_sampling_arguments`)."""
    return [part for n, v in request.as_dict().items() if v is not None
            for part in ("--" + n.replace("_", "-"), str(v))]


def sampling_from_args(args: Any) -> SamplingRequest:
    """The SamplingRequest of parsed `add_sampling_arguments` flags, checked."""
    request = SamplingRequest(**{n: getattr(args, n) for n in SAMPLING_FIELDS})
    request.check()
    return request


# -- act --------------------------------------------------------------------------------------
@dataclass(kw_only=True)
class ActRequest(SamplingRequest):
    """One chunk for one observation window: the sampling settings (SamplingRequest's fields)
    and these."""
    observation: Observation = field(metadata=meta(
        "The last T_o observations: a list of T_o flat vectors in the policy's observation key "
        "order, or an object keyed by observation name with T_o rows each (gRPC: the oneof "
        "`flat` or `keyed`)."))
    images: dict[str, ImageWindow] | None = opt(
        "Image policies (`image_shapes` in the listing): per camera the last T_o frames, oldest "
        "first, each C x H x W in [0, 255]: on HTTP a list of T_o frames, each a nested list of "
        "integers or a base64 PNG / JPEG string; on gRPC a uint8 `Tensor8` (T_o, C, H, W). A "
        f"frame may have at most {MAX_IMAGE_PIXELS} pixels and a PNG / JPEG at most "
        f"{MAX_IMAGE_BYTES} bytes (server defaults, RAGDP_MAX_IMAGE_PIXELS and "
        "RAGDP_MAX_IMAGE_BYTES); the whole request stays under the body limit.")
    policy: str | None = opt("The policy to run (`name` in the listing). Default: the server's "
                             "default policy (`is_default` in the listing).", min_length=1)
    seed: int | None = opt("Sampling seed in [0, 2^64); drawn by the server (and returned) "
                           "when absent. Equal seeds give equal actions.", ge=0, lt=SEED_LIMIT)
    return_chunk: bool = field(default=False, metadata=meta(
        "Also return the full T_p-step chunk."))
    session: str | None = opt(
        "ragdp-warm: the robot's session id (any string up to 128 characters). The server "
        "keeps its last chunk (bounded, expiring) to warm-start the next call; gRPC StreamAct "
        "is a session by itself.", min_length=1)
    reset: bool = field(default=False, metadata=meta(
        "A new episode in this session: start without the previous chunk."))
    committed: Matrix | None = opt(
        "Real-time execution (docs/api.md, Real time): the actions, in raw units, one row per "
        "control step, that the robot will execute from the observation's last step on "
        "before this chunk takes over (the head of its action queue while the call is in "
        "flight), at most `max_committed` rows. The chunk is sampled with them held fixed "
        "(inpainting by replacement at every step): its first rows are these, the rest "
        "continues from them.")
    executed_steps: int | None = opt(
        "ragdp-warm: the control steps the robot executed since the session's previous call's "
        "observation; the previous chunk is shifted by them. Unset: `n_action_steps` (a robot "
        "that executes T_a actions per call and waits for the next).", ge=0)
    timeout_ms: float | None = opt(
        "Deadline in ms from arrival: a request still queued when it passes is dropped, not "
        "computed (504). Also accepted as the X-Request-Timeout-Ms header; gRPC uses the call's "
        "deadline.", gt=0.0, transport="http")


@dataclass
class Timing:
    queue: float = field(metadata=meta("Arrival to the start of its batch, ms."))
    retrieve: float = field(metadata=meta("Knowledge-base search of the whole batch, ms."))
    denoise: float = field(metadata=meta("Denoising of the whole batch, ms."))
    total: float = field(metadata=meta("Arrival to reply inside the server, ms."))


@dataclass
class Retrieval:
    distance: float = field(metadata=meta("L2 distance of the query to the retrieved key."))
    demo: str = field(metadata=meta("The demonstration the retrieved chunk comes from."))
    step: int = field(metadata=meta("Its step inside that demonstration."))


@dataclass
class ActResponse:
    policy: str = field(metadata=meta("The policy that ran."))
    actions: Matrix = field(metadata=meta("T_a x action_dim, un-normalised, ready to execute."))
    nfe: int = field(metadata=meta("Network evaluations spent on this chunk."))
    seed: int = field(metadata=meta("The seed used (drawn when the request had none)."))
    sampler: str = field(metadata=meta("The sampler used."))
    base: str = field(metadata=meta("The solver that ran."))
    num_steps: int = field(metadata=meta("T of the schedule used."))
    leap_ratio: float = field(metadata=meta("The leap ratio used (0 for plain samplers)."))
    start: str = field(metadata=meta(
        "Where the denoising started: `prior` (noise), `retrieved` (a noised retrieved chunk), "
        "`retrieved-only` (the retrieved chunk itself, no network evaluation) or `warm` (the "
        "session's previous chunk, shifted)."))
    timing_ms: Timing = field(metadata=meta("Where the time went inside the server."))
    batch_size: int = field(metadata=meta("How many requests ran in the same batch."))
    request_id: str = field(metadata=meta("The request's id (also the X-Request-Id header); "
                                          "the server's log lines carry it."))
    chunk: Matrix | None = opt("T_p x action_dim, when `return_chunk` was set.")
    retrieval: Retrieval | None = opt("The retrieved neighbour, for samplers that retrieve.")


# -- listing ----------------------------------------------------------------------------------
@dataclass(kw_only=True)
class SamplerDefaults(SamplingRequest):
    """A request resolved by the server: every sampling setting it runs (sampler, num_steps,
    leap_ratio, base always set; start_sigma and retrieval_k where they apply) and its cost."""
    nfe: int = field(metadata=meta("Network evaluations this request costs."))


@dataclass
class PolicyInfo:
    name: str = field(metadata=meta("The name to send as `policy`: `<task>-<policy>`, or "
                                    "`<NAME>-<policy>` for a bundle served as NAME=DIR."))
    policy: str = field(metadata=meta("The policy's name inside its bundle."))
    task: str = field(metadata=meta("The task it was trained for."))
    bundle: str = field(metadata=meta("The bundle directory it was loaded from."))
    model: str = field(metadata=meta(
        "Its noise model: `vp` (DDPM, epsilon- or sample-predicting), `ve` (EDM) or `ctm` (a "
        "consistency-trajectory student)."))
    is_default: bool = field(metadata=meta(
        "The bundle's default policy for its task (and, for the first bundle, the server's "
        "default for requests without `policy`)."))
    observation_keys: list[str] = field(metadata=meta("Observation keys, in the flat order."))
    observation_dims: dict[str, int] = field(metadata=meta("Dimension of each key."))
    obs_dim: int = field(metadata=meta("Sum of the dimensions."))
    action_dim: int = field(metadata=meta("Action dimension."))
    n_obs_steps: int = field(metadata=meta("T_o: observations per request."))
    horizon: int = field(metadata=meta("T_p: steps of a predicted chunk."))
    n_action_steps: int = field(metadata=meta("T_a: actions returned (from step T_o - 1)."))
    samplers: list[str] = field(metadata=meta("The samplers this policy offers."))
    max_steps: int = field(metadata=meta("The largest num_steps."))
    max_nfe: int = field(metadata=meta("The server's cap on network evaluations per request."))
    defaults: SamplerDefaults = field(metadata=meta("What a request without sampler settings "
                                                    "runs."))
    sampler_defaults: dict[str, SamplerDefaults] = field(metadata=meta(
        "Per offered sampler, the settings a request naming only that sampler runs."))
    knowledge_base_entries: int = field(metadata=meta("Entries of its knowledge base."))
    fingerprint: str = field(metadata=meta(
        "sha256 over the weights, knowledge base, normalisers and settings that decide the "
        "actions (not the name or defaults): equal fingerprints, same actions for the same "
        "request and seed."))
    image_shapes: dict[str, list[int]] = field(default_factory=dict, metadata=meta(
        "Image policies: per camera key the frame shape [C, H, W] that `images` must send "
        "(empty for state-only policies)."))
    engine: str = field(default="", metadata=meta(
        "What runs its network now: `building` (served on the eager reference network while "
        "its fast engine is built; it answers the same, slower), `ready` (on its fast engine), "
        "`eager` (on the reference network, as the server was told: RAGDP_BACKEND=eager), "
        "`failed` or `stopped` (building ended without an engine: eager from then on); empty "
        "from a server older than this field. The rollout tools wait while it is `building`."))
    max_committed: int = field(default=0, metadata=meta(
        "The most actions a request's `committed` may hold: the chunk's steps from the "
        "observation's last one on, T_p - T_o + 1."))


@dataclass
class PolicyList:
    policies: list[PolicyInfo] = field(metadata=meta("Every policy being served."))


# -- admin: growing a knowledge base while serving (HTTP only) ---------------------------------
@dataclass
class Demonstration:
    name: str = field(metadata=meta(
        "Its name in the knowledge base (shown as a retrieval's `demo`); new and unique, so a "
        "retried call cannot add it twice.", min_length=1))
    observation: dict[str, Matrix] = field(metadata=meta(
        "Per observation key of the policy, one row per step, in raw units as the robot "
        "observed them (the keys and dims of `/v1/policies`)."))
    actions: Matrix = field(metadata=meta(
        "One row per step (as many as observations): the actions executed, in raw units."))


@dataclass
class AddDemonstrations:
    demonstrations: list[Demonstration] = field(metadata=meta(
        "Episodes to add (a robot's successful episodes, teleoperated corrections, a new "
        "demonstration file read by `python -m ragdp.kb add`).", min_length=1))
    policy: str | None = opt("A served policy whose bundle's knowledge base grows (every "
                             "policy of that bundle serves from it); default: the default one.")
    source: str | None = opt("Where they come from: recorded in the bundle's manifest.")


@dataclass
class KnowledgeBaseUpdate:
    bundle: str = field(metadata=meta("The bundle directory rewritten."))
    demonstrations_added: int = field(metadata=meta("Episodes added."))
    entries_before: int = field(metadata=meta("Knowledge base entries before."))
    entries: int = field(metadata=meta("Entries now (one per window of every demonstration)."))
    fingerprints: dict[str, str] = field(metadata=meta(
        "The new fingerprint of each served policy of the bundle (`/v1/policies` shows the "
        "same from now on): results recorded before and after do not mix."))
    ms: float = field(metadata=meta("Time to build, persist and swap the new index."))


# -- errors -----------------------------------------------------------------------------------
class Code(enum.Enum):
    """Every error the server answers, with its HTTP status, gRPC status and whether a client
    may retry it (the request was not computed and may succeed later)."""
    #                     label                 HTTP  gRPC status          retryable
    MALFORMED_JSON = ("malformed_json", 400, "INVALID_ARGUMENT", False)
    BAD_REQUEST = ("bad_request", 400, "INVALID_ARGUMENT", False)
    UNAUTHENTICATED = ("unauthenticated", 401, "UNAUTHENTICATED", False)
    PERMISSION_DENIED = ("permission_denied", 403, "PERMISSION_DENIED", False)
    NOT_FOUND = ("not_found", 404, "UNIMPLEMENTED", False)
    METHOD_NOT_ALLOWED = ("method_not_allowed", 405, "UNIMPLEMENTED", False)
    REQUEST_TIMEOUT = ("request_timeout", 408, "DEADLINE_EXCEEDED", False)
    PAYLOAD_TOO_LARGE = ("payload_too_large", 413, "RESOURCE_EXHAUSTED", False)
    HEADERS_TOO_LARGE = ("headers_too_large", 431, "RESOURCE_EXHAUSTED", False)
    CONFLICT = ("conflict", 409, "FAILED_PRECONDITION", False)
    INVALID_ARGUMENT = ("invalid_argument", 422, "INVALID_ARGUMENT", False)
    INTERNAL = ("internal", 500, "INTERNAL", False)
    UNAVAILABLE = ("unavailable", 503, "UNAVAILABLE", True)
    RESOURCE_EXHAUSTED = ("resource_exhausted", 503, "RESOURCE_EXHAUSTED", True)
    DEADLINE_EXCEEDED = ("deadline_exceeded", 504, "DEADLINE_EXCEEDED", True)

    @property
    def label(self) -> str:
        return self.value[0]

    @property
    def http_status(self) -> int:
        return self.value[1]

    @property
    def grpc_name(self) -> str:
        return self.value[2]

    @property
    def retryable(self) -> bool:
        return self.value[3]

    @classmethod
    def from_label(cls, label: str | None) -> Code | None:
        return next((c for c in cls if c.label == label), None)


CODE_WHEN = {
    Code.MALFORMED_JSON: "the body is not JSON (bad syntax or UTF-8, nesting too deep)",
    Code.BAD_REQUEST: "HTTP only: the request itself is malformed (framing, a bad or repeated "
                      "Content-Length); the connection is closed",
    Code.UNAUTHENTICATED: "API key missing or wrong (`Authorization: Bearer <key>` or "
                          "`x-api-key`; gRPC metadata the same)",
    Code.PERMISSION_DENIED: "admin calls: the admin key is missing or wrong, or the server "
                            "has none (RAGDP_ADMIN_KEY unset: admin calls are off)",
    Code.NOT_FOUND: "no such path",
    Code.METHOD_NOT_ALLOWED: "wrong HTTP method for the path",
    Code.REQUEST_TIMEOUT: "HTTP only: the whole body did not arrive within the server's body "
                          "deadline (the connection is closed)",
    Code.PAYLOAD_TOO_LARGE: "body over the server's size limit",
    Code.HEADERS_TOO_LARGE: "HTTP only: request line and headers over the server's limit "
                            "(RAGDP_MAX_HEADER_BYTES); the connection is closed",
    Code.CONFLICT: "admin calls: the bundle cannot take the change now (not writable, "
                   "changed on disk since it was loaded, a demonstration name already in its "
                   "knowledge base)",
    Code.INVALID_ARGUMENT: "a request the server cannot run: wrong type, shape or key, NaN/inf, "
                           "unknown policy or sampler, a setting out of range, a request over "
                           "the NFE cap, an unknown field",
    Code.INTERNAL: "a failure inside the server (logged with the request id, counted); also a "
                   "non-finite result, which is never returned as actions",
    Code.UNAVAILABLE: "still loading, or shutting down (`Retry-After: 1`)",
    Code.RESOURCE_EXHAUSTED: "the queue is full, an admin call while two are in progress, or "
                             "(HTTP) every connection the server allows has a request in "
                             "progress: refused at once (`Retry-After: 1`)",
    Code.DEADLINE_EXCEEDED: "the request's deadline passed while it was queued: dropped, not "
                            "computed",
}

ERROR_CODE_KEY = "ragdp-code"       # gRPC trailing metadata: the error's label
REQUEST_ID_KEY = "x-request-id"     # HTTP header and gRPC metadata: the request's id


@dataclass
class ErrorBody:
    detail: str = field(metadata=meta("What is wrong and where."))
    code: str = field(metadata=meta("One of the codes in the error table."))
    request_id: str | None = opt("The request's id, when it got one.")


# The messages shared with ragdp/v1/policy.proto, by proto message name.
MESSAGES: dict[str, type] = {
    "ActRequest": ActRequest, "ActResponse": ActResponse, "Timing": Timing,
    "Retrieval": Retrieval, "SamplerDefaults": SamplerDefaults, "PolicyInfo": PolicyInfo,
    "ListPoliciesResponse": PolicyList,
}
