"""`RemotePolicy`: a served policy as a local object, for a robot's control loop.

    from ragdp_client import RemotePolicy
    policy = RemotePolicy("http://127.0.0.1:8000", task="square_ph")   # or grpc://HOST:50051
    actions = policy.act(observation)     # (T_o, obs_dim) or {key: (T_o, dim)} -> (T_a, A)

With no `policy`, the task's default policy (`is_default` in the listing) is used, or the one
policy of the task that offers the asked `sampler`; only a real ambiguity is an error.
"""

from __future__ import annotations

import dataclasses
import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np

from ragdp_wire.contract import (
    SAMPLING_FIELDS,
    ActRequest,
    ActResponse,
    PolicyInfo,
    SamplingRequest,
)

from .transport import RetryPolicy, Tls, Transport, connect


class PolicyChoiceError(ValueError):
    """No served policy fits, or several do; `choices` are the candidates' names."""

    def __init__(self, message: str, choices: list[str]):
        super().__init__(message)
        self.choices = choices


def select_policy(policies: list[PolicyInfo], task: str | None = None,
                  name: str | None = None, sampler: str | None = None) -> PolicyInfo:
    """The policy a client means: by `name`; else among the `task`'s policies (all policies
    when `task` is None), the one offering `sampler` (the default one if several do), or the
    default one when no sampler is asked for."""
    names = [p.name for p in policies]
    if name is not None:
        for p in policies:
            if p.name == name:
                return p
        raise PolicyChoiceError(f"the server has no policy {name!r}; it serves {names}", names)
    pool = [p for p in policies if task is None or p.task == task]
    if not pool:
        raise PolicyChoiceError(f"the server serves no policy for task {task!r}; it serves "
                                f"{names}", names)
    if sampler is not None:
        offering = [p for p in pool if sampler in p.samplers]
        if not offering:
            offered = {p.name: p.samplers for p in pool}
            raise PolicyChoiceError(f"no policy for {task or 'this server'} offers sampler "
                                    f"{sampler!r}: {offered}", [p.name for p in pool])
        pool = offering
    if len(pool) == 1:
        return pool[0]
    defaults = [p for p in pool if p.is_default]
    if len(defaults) == 1:
        return defaults[0]
    choices = [p.name for p in pool]
    raise PolicyChoiceError(f"{len(choices)} policies fit ({choices}) and none is the "
                            f"declared default: name one", choices)


class RemotePolicy:
    """A policy behind a ragdp server. The sampling request given here (`sampling`, and/or
    its fields as keywords: `sampler="ragdp-warm", num_steps=2`) applies to every call (unset
    fields: the policy's default request); `act` returns un-normalised actions to execute."""

    def __init__(self, server: str = "http://127.0.0.1:8000", *, task: str | None = None,
                 policy: str | None = None, sampling: SamplingRequest | None = None,
                 api_key: str | None = None, timeout_s: float = 30.0,
                 retry: RetryPolicy = RetryPolicy(), transport: Transport | None = None,
                 tls: Tls = Tls(), **settings: Any):
        """`server`: http(s)://HOST:PORT or grpc(s)://HOST:PORT; `tls`: the CA file to trust
        and the client certificate to present over https / grpcs (default: RAGDP_CA_FILE,
        RAGDP_CLIENT_CERT, RAGDP_CLIENT_KEY)."""
        unknown = sorted(set(settings) - set(SAMPLING_FIELDS))
        if unknown:
            raise TypeError(f"unknown arguments {unknown}; sampling settings are "
                            f"{', '.join(SAMPLING_FIELDS)}")
        self.sampling = dataclasses.replace(sampling or SamplingRequest(), **settings)
        self.sampling.check()
        self.transport = transport or connect(server, api_key, timeout_s, retry, tls)
        self.info = select_policy(self.transport.policies(), task, policy,
                                  self.sampling.sampler)
        self.last: ActResponse | None = None
        self.reset()

    def reset(self) -> None:
        """A new episode: a fresh warm-start session (ragdp-warm), reset at the next call."""
        self.session, self._reset = f"robot-{uuid.uuid4().hex}", True

    @property
    def name(self) -> str:
        return self.info.name

    def request(self, observation: Any, seed: int | None = None,
                return_chunk: bool = False, images: Mapping[str, Any] | None = None,
                committed: Any = None, executed_steps: int | None = None) -> ActResponse:
        """One call; the whole response (actions, nfe, timing, retrieval, ...). `images` (image
        policies, `info.image_shapes`): per camera its last T_o frames, a uint8 array
        (T_o, C, H, W); over HTTP a frame may also be a base64 PNG / JPEG string. Real-time
        execution (ragdp_client.realtime): `committed`, the actions the robot executes from
        the observation's last step on while this call is in flight (held fixed in the
        chunk); `executed_steps`, the steps executed since the previous call's observation."""
        if isinstance(observation, Mapping):
            obs: Any = {k: np.asarray(v, dtype=np.float32) for k, v in observation.items()}
        else:
            obs = np.asarray(observation, dtype=np.float32)
        req = ActRequest(observation=obs, policy=self.info.name, seed=seed,
                         return_chunk=return_chunk, session=self.session, reset=self._reset,
                         images=dict(images) if images else None,
                         committed=None if committed is None else np.asarray(committed,
                                                                             np.float32),
                         executed_steps=executed_steps, **self.sampling.as_dict())
        self.last = self.transport.act(req)
        self._reset = False
        return self.last

    def act(self, observation: Any, seed: int | None = None,
            images: Mapping[str, Any] | None = None) -> np.ndarray:
        """The next T_a actions (float32, T_a x action_dim) for the last T_o observations (and
        camera frames)."""
        return self.request(observation, seed, images=images).actions

    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
