"""The robot-side real-time driver (ragdp_client.realtime.RealtimeClient) against a real server
on loopback: with an injected network delay it never leaves the queue empty while a call is
shorter than the chunk, executes every action at the step it was planned for, and sends its
committed prefix; when the server restarts mid-episode the robot holds, never executes a
stale action, and resumes once the server answers again."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_service_support import flat, free_port, running, windows

from ragdp_client import RemotePolicy, RetryPolicy
from ragdp_client.realtime import RealtimeClient

EDM = "square_ph-edm"
HZ = 20.0


@pytest.fixture(scope="module")
def obs(square_demos) -> np.ndarray:
    return flat(windows(square_demos, 1)[0])[-1]


class Delayed:
    """A transport with `delay_s` of network added to every call (both ways together)."""

    def __init__(self, transport, delay_s: float):
        self.transport, self.delay_s, self.committed = transport, delay_s, []

    def act(self, request):
        self.committed.append(None if request.committed is None else len(request.committed))
        time.sleep(self.delay_s)
        return self.transport.act(request)

    def __getattr__(self, name):
        return getattr(self.transport, name)


class Robot:
    """What the control loop drives: counts its holds and actions."""

    def __init__(self, obs: np.ndarray):
        self.obs, self.acted, self.held = obs, [], 0

    def observe(self) -> np.ndarray:
        return self.obs + 0.001 * len(self.acted)

    def act(self, action) -> None:
        self.acted.append(np.asarray(action))

    def hold(self) -> None:
        self.held += 1


def _planned_at_their_step(stats) -> bool:
    return all(p is None or p == i for i, p in enumerate(stats.planned))


def test_with_a_network_delay_the_robot_never_waits_and_commits_its_prefix(tiny_bundle, obs):
    with running(tiny_bundle) as srv:
        policy = RemotePolicy(srv.http_url, policy=EDM, sampler="ragdp-warm", num_steps=1)
        policy.transport = Delayed(policy.transport, 0.1)
        robot = Robot(obs)
        client = RealtimeClient(policy, HZ, seed=7)
        stats = client.run(robot.observe, robot.act, robot.hold, max_steps=60)
        policy.close()
    assert stats.steps == 60 and len(robot.acted) + robot.held == 60
    assert _planned_at_their_step(stats)
    assert stats.calls >= 5 and stats.failures == 0
    d = max(stats.delay_steps)
    assert 2 <= min(stats.delay_steps) and d < client.keep     # 100 ms at 20 Hz and more
    assert stats.stalls == 0 and stats.start_wait >= 2
    # after the first answer each request carries the actions executed while it flies
    sent = policy.transport.committed
    assert sent[0] is None and all(k is not None and k >= 2 for k in sent[2:])


def test_a_server_restart_makes_the_robot_hold_then_resume_without_stale_actions(tiny_bundle,
                                                                                 obs):
    http, grpc_port = free_port(), free_port()
    kw = {"http_port": http, "grpc_port": grpc_port}
    srv = running(tiny_bundle, **kw)
    server = srv.__enter__()
    policy = RemotePolicy(server.http_url, policy=EDM, sampler="ragdp-warm", num_steps=1,
                          retry=RetryPolicy(budget_s=60, max_backoff_s=0.2))
    robot = Robot(obs)
    client = RealtimeClient(policy, HZ, seed=3)
    out = {}
    loop = threading.Thread(target=lambda: out.update(stats=client.run(
        robot.observe, robot.act, robot.hold, max_steps=400)))
    loop.start()
    try:
        deadline = time.monotonic() + 60
        while client.stats.calls < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert client.stats.calls >= 5
        srv.__exit__(None, None, None)                      # the server goes away
        down = client.stats.steps
        time.sleep(1.5)
        held_while_down = robot.held
        srv = running(tiny_bundle, **kw)                     # and comes back, same ports
        srv.__enter__()
        calls = client.stats.calls
        deadline = time.monotonic() + 120
        while client.stats.calls < calls + 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert client.stats.calls >= calls + 5, "did not resume"
        client.cancel()
        loop.join(60)
    finally:
        client.cancel()
        srv.__exit__(None, None, None)
        policy.close()
    stats = out["stats"]
    assert held_while_down > 0 and stats.stalls > 0           # it held while the server was down
    assert _planned_at_their_step(stats)                      # and never ran a stale action
    resumed = [i for i, p in enumerate(stats.planned) if p is not None and i > down + 30]
    assert resumed                                            # it acts again after the restart
