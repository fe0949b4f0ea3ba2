"""Real-time execution on the simulated clock (issue 32): the action queue never executes an
action at another step than it was planned for, the loop's delays, holds, stalls and jerks are
what the clock says (on the real Push-T simulator, with a scripted chunk source), and
`client.rollout --realtime` against a real server repeats its per-seed outcomes at a fixed
delay."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_client import ServerProcess

from envs.episode import Chunk
from envs.realtime import Realtime, run_realtime_episode
from envs.runner import ResumeMismatch, check_same_run, read_records, records_path
from envs.tasks import make_env
from ragdp_client.realtime import ActionQueue, DelayEstimate, delay_steps, jerks

ROOT = Path(__file__).resolve().parents[1]


def test_the_queue_drops_what_is_gone_and_keeps_each_action_at_its_step():
    q = ActionQueue("latest")
    chunk = np.arange(10.0)[:, None]                 # action i is for step 100 + i
    assert q.merge(chunk, 100, 0, now=103, keep=4) == 3       # steps 100-102 gone
    assert q.ahead(103) == 4
    assert [q.pop(s).step for s in (103, 104)] == [103, 104]
    assert q.pop(106).action[0] == 6 and q.pop(107) is None    # 105 skipped, then empty
    # another chunk over the queue: averaged where both plan the same step, latest beyond
    for name, expect in (("latest", 20.0), ("average", 12.5), ("weighted", 15.5)):
        q = ActionQueue(name)
        q.merge(np.full((8, 1), 5.0), 0, 0, now=0, keep=8)
        q.merge(np.full((8, 1), 20.0), 2, 1, now=4, keep=3)     # for steps 2.., 4-6 kept
        got = [q.pop(s) for s in range(4, 8)]
        assert [g.step for g in got[:3]] == [4, 5, 6] and got[3] is None   # 7: past its end
        assert got[0].action[0] == pytest.approx(expect) and got[0].chunk == 1
    with pytest.raises(ValueError, match="aggregate"):
        ActionQueue("median")


def test_delays_thresholds_and_jerks():
    assert delay_steps(0.0, 20) == 0 and delay_steps(0.05, 20) == 1
    assert delay_steps(0.051, 20) == 2 and delay_steps(0.2, 10) == 2
    est = DelayEstimate(window=3)
    assert est.threshold() == 1 and est.threshold(fixed=5) == 5
    est.add(1)
    assert est.threshold() == 2                       # d + 1 = 2 d at d = 1
    for d in (2, 6, 3, 1):
        est.add(d)
    assert est.steps == 6 and est.threshold() == 12   # 2 d: see the rollout test below
    est.add(1)
    assert est.steps == 3 and est.threshold() == 6    # the 6 left the window
    a = [np.array([0.0]), np.array([1.0]), np.array([3.0]), np.array([3.5]), np.array([9.0])]
    boundary, within = jerks([(a[0], 0), (a[1], 0), (a[2], 1), (a[3], 1), (a[4], None)])
    assert boundary == pytest.approx(2.0) and within == pytest.approx(0.75)


def test_a_summary_made_under_another_threshold_rule_does_not_resume():
    rt = Realtime("prefix", delay_steps=4)
    assert rt.as_dict()["threshold_rule"] == "d + max(d, 1)"
    fixed, sync = Realtime("prefix", threshold=8).as_dict(), Realtime("sync").as_dict()
    assert "threshold_rule" not in fixed and "threshold_rule" not in sync
    header = {"task": "pusht", "realtime_config": rt.as_dict()}
    check_same_run(Path("same.json"), header, header)
    former = {k: v for k, v in rt.as_dict().items() if k != "threshold_rule"}
    with pytest.raises(ResumeMismatch, match="realtime_config"):
        check_same_run(Path("old.json"), {**header, "realtime_config": former}, header)


class Recording:
    """The real Push-T env, recording what it is stepped with."""

    def __init__(self):
        self.env = make_env("pusht")
        self.spec, self.actions = self.env.spec, []

    def reset(self, seed):
        self.actions = []
        return self.env.reset(seed)

    def step(self, action):
        self.actions.append(np.array(action))
        return self.env.step(action)

    def score(self):
        return self.env.score()


class Planner:
    """A chunk source whose action for step t is the target (100 + t, 100 + chunk): each
    executed action says which step it was planned for and by which call."""
    max_committed = 15

    def __init__(self, horizon: int = 15):
        self.horizon, self.calls, self.step, self.kw, self.sent = horizon, 0, 0, [], []

    def begin_episode(self, seed):
        self.calls = 0

    def __call__(self, window, **kw):
        self.kw.append(kw)
        start = self.step                     # set by the test's clock below
        self.sent.append(start)
        ahead = np.array([[100.0 + start + i, 100.0 + self.calls] for i in range(self.horizon)])
        self.calls += 1
        return Chunk(ahead[:8], {"nfe": 1}, ahead=ahead)


def _run(mode: str, d: int, steps: int = 60, **kw):
    env, act = Recording(), Planner()
    orig = env.step

    def step(a):               # the planner learns the step a call is sent at from the env
        act.step = len(env.actions) + 1
        return orig(a)
    env.step = step
    act.step = 0
    rec = run_realtime_episode(env, 5, act, 2, 8, Realtime(mode, delay_steps=d, **kw), steps)
    return rec, env.actions, act


@pytest.mark.parametrize("mode", ["async", "prefix"])
def test_async_and_prefix_execute_each_action_at_its_planned_step_without_stalls(mode):
    for d in (0, 1, 4, 7):
        rec, actions, act = _run(mode, d)
        held = [i for i, a in enumerate(actions) if a[0] != 100.0 + i]
        rt = rec.realtime
        assert held == list(range(d)), (d, held)        # only the wait for the first chunk
        assert rt["stalls"] == 0 and rt["start_wait_steps"] == d == rt["idle_steps"]
        assert rt["delay_steps"] == [d] * rec.calls and rec.length == 60
        # within a chunk the target moves 1 a step, across a switch also 1 in the chunk's id
        assert rt["within_jerk"] == pytest.approx(1.0)
        assert rt["boundary_jerk"] == pytest.approx(np.sqrt(2.0))
        # the threshold adapts to the delay (d + max(d, 1) actions left): the next call goes
        # out after 8 - threshold actions of a chunk (at once if that is < 0) and lands d
        # steps later, so no action runs more than T_a - 1 = 7 steps after the step its call
        # was sent at, as when the robot waits, until d > T_a / 2
        period = max(8 - d - max(d, 1), 0) + d
        offsets = [i - act.sent[int(a[1]) - 100] for i, a in enumerate(actions) if i >= d]
        assert min(offsets) == d and max(offsets) == (6 if d == 0 else max(7, 2 * d - 1))
        assert all(k["executed_steps"] == period for k in act.kw[2:])
        if mode == "prefix" and d:
            assert all(len(k["committed"]) == d for k in act.kw[2:])
        else:
            assert all(k.get("committed") is None for k in act.kw)


def test_a_call_longer_than_the_chunk_stalls_and_sync_holds_while_waiting():
    rec, actions, _ = _run("async", 12)
    assert rec.realtime["stalls"] > 0          # 12 steps of delay, 8 actions per chunk
    first = rec.realtime["start_wait_steps"]
    stale = [i for i, a in enumerate(actions) if i > first and a[0] != 100.0 + i
             and not np.allclose(a, actions[i - 1])]
    assert not stale                            # a held step repeats the last target
    rec, actions, _ = _run("sync", 3, steps=40)
    rt = rec.realtime
    # wait 3, then 8 actions of the chunk from its start, again: 40 steps = 3 waits + 29
    assert rt["idle_steps"] == 12 and rt["stalls"] == 0 and rt["delay_steps"] == [3] * 4
    for c in range(3):
        run = actions[3 + 11 * c:11 + 11 * c]
        assert [a[1] for a in run] == [100.0 + c] * 8


@pytest.mark.slow
def test_the_rollout_repeats_its_outcomes_at_a_fixed_delay(tmp_path):
    """`client.rollout --task pusht --realtime --delay-steps 4` twice against the shipped
    Push-T bundle: the same per-seed outcomes and lengths, whatever each call took."""
    server = ServerProcess(ROOT / "models" / "pusht")
    try:
        runs = []
        for i in range(2):
            out = tmp_path / f"run{i}.json"
            subprocess.run([sys.executable, "-m", "client.rollout", "--no-progress", "--task",
                            "pusht", "--server", server.http, "--episodes", "3", "--num-envs",
                            "2", "--max-steps", "80", "--realtime", "--delay-steps", "4",
                            "--out", str(out)], cwd=ROOT, check=True, capture_output=True,
                           timeout=600)
            s = json.loads(out.read_text())
            assert s["realtime_config"]["mode"] == "prefix" and s["realtime"]["stalls"] == 0
            runs.append(sorted((r.seed, r.success, r.length, r.score["coverage"])
                               for r in read_records(records_path(out))))
        assert runs[0] == runs[1] and len(runs[0]) == 3
    finally:
        server.kill()
