"""HTTP request and response bodies (and so the OpenAPI schema)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from .requests import SEED_LIMIT, ActInput

Matrix = list[list[float]]


class ActRequestBody(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "policy": "square_ph-edm", "sampler": "ragdp-ve", "leap_ratio": 0.75,
        "observation": {"robot0_eef_pos": [[0.1, 0.0, 1.0], [0.1, 0.0, 1.0]], "...": "..."}}]})

    observation: Matrix | dict[str, Matrix] = Field(
        description="The last T_o observations: a list of T_o flat vectors in the policy's "
                    "observation key order, or an object keyed by observation name with T_o "
                    "rows each.")
    policy: str | None = Field(None, description="Optional when exactly one policy is loaded.")
    sampler: str | None = Field(None, description="Default: the policy's default sampler.")
    num_steps: int | None = Field(None, description="T of the schedule.")
    leap_ratio: float | None = Field(None, description="r in [0, 1), ragdp samplers only.")
    base: str | None = Field(None, description="Base solver of a ragdp sampler.")
    seed: int | None = Field(None, ge=0, lt=SEED_LIMIT,
                             description="Drawn by the server (and returned) when absent.")
    return_chunk: bool = Field(False, description="Also return the full T_p-step chunk.")
    timeout_ms: float | None = Field(
        None, gt=0, description="Deadline: a request still queued after this is dropped (504). "
                                "Also accepted as the X-Request-Timeout-Ms header.")

    def to_input(self, timeout_ms: float | None = None) -> ActInput:
        t = self.timeout_ms if self.timeout_ms is not None else timeout_ms
        return ActInput(observation=self.observation, policy=self.policy, sampler=self.sampler,
                        num_steps=self.num_steps, leap_ratio=self.leap_ratio, base=self.base,
                        seed=self.seed, return_chunk=self.return_chunk,
                        timeout_s=None if t is None else t / 1e3)


class Timing(BaseModel):
    queue: float
    retrieve: float
    denoise: float
    total: float


class Retrieval(BaseModel):
    distance: float
    demo: str
    step: int


class ActResponseBody(BaseModel):
    policy: str
    actions: Matrix = Field(description="T_a x action_dim, un-normalised, ready to execute.")
    chunk: Matrix | None = Field(None, description="T_p x action_dim, when asked for.")
    nfe: int
    seed: int
    sampler: str
    base: str
    num_steps: int
    leap_ratio: float
    timing_ms: Timing
    retrieval: Retrieval | None
    batch_size: int = Field(description="How many requests ran in the same batch.")


class SamplerDefaults(BaseModel):
    sampler: str
    num_steps: int
    leap_ratio: float


class PolicyInfo(BaseModel):
    name: str = Field(description="The name to send as `policy`.")
    policy: str = Field(description="The policy's name inside its bundle.")
    task: str
    bundle: str
    model: str
    observation_keys: list[str]
    observation_dims: dict[str, int]
    obs_dim: int
    action_dim: int
    n_obs_steps: int
    horizon: int
    n_action_steps: int
    samplers: list[str]
    max_steps: int
    defaults: SamplerDefaults
    knowledge_base_entries: int
    fingerprint: str = Field(description="sha256 over the weights, knowledge base, normalisers "
                             "and settings that decide the actions; equal fingerprints, same "
                             "actions for the same request and seed.")


class PolicyList(BaseModel):
    policies: list[PolicyInfo]


class ErrorBody(BaseModel):
    detail: str
    code: str
