"""The in-process evaluator on a real simulator: the shared episode loop, its output files,
and an end-to-end alignment check (executing retrieved expert chunks on the demos' own seeds
reproduces their success)."""

import gzip
import json
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from envs.episode import EpisodeRecord, summarize, wilson_interval
from envs.runner import RecordSink, read_lines, read_records, records_path

ROOT = Path(__file__).resolve().parents[1]


def _evaluate(*args):
    out = subprocess.run([sys.executable, "-m", "envs.evaluate", "--no-progress", *map(str, args)],
                         check=True, capture_output=True, text=True, timeout=600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _evaluate_fails(*args):
    return subprocess.run([sys.executable, "-m", "envs.evaluate", "--no-progress",
                           *map(str, args)], check=False, capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow
def test_executing_retrieved_chunks_on_demo_seeds_succeeds(tiny_bundle, square_demos, tmp_path):
    with h5py.File(square_demos) as f:
        seeds = sorted(int(f[f"data/{n.decode()}"].attrs["seed"]) for n in f["mask/train"][:])
    # r = 0.995 on the 100-step DDPM model: floor(0.005 * 100) = 0 denoising steps, so the
    # retrieved expert chunk is executed as is (the paper's r -> 1)
    summary = _evaluate("--bundle", tiny_bundle, "--task", "square_ph", "--policy", "ddpm",
                        "--sampler", "ragdp-vp", "--leap-ratio", "0.995", "--episodes", 1,
                        "--seed", seeds[0], "--workers", 1, "--out", tmp_path / "s0.json")
    assert summary["nfe_per_call"] == 0
    wins = summary["successes"]
    for s in seeds[1:]:
        wins += _evaluate("--bundle", tiny_bundle, "--task", "square_ph", "--policy", "ddpm",
                          "--sampler", "ragdp-vp", "--leap-ratio", "0.995", "--episodes", 1,
                          "--seed", s, "--workers", 1)["successes"]
    assert wins >= len(seeds) - 1, (wins, seeds)


@pytest.mark.slow
def test_evaluator_writes_summary_and_episode_lines_and_resumes(tiny_bundle, tmp_path):
    out = tmp_path / "ev.json"
    args = ["--bundle", tiny_bundle, "--task", "square_ph", "--policy", "edm", "--sampler",
            "dpmpp", "--num-steps", 3, "--max-steps", 16, "--workers", 2, "--out", out]
    s = _evaluate(*args, "--episodes", 2)
    lines = [json.loads(x) for x in read_lines(records_path(out))]
    assert sorted(r["seed"] for r in lines) == [100000, 100001]
    assert all(r["length"] == 16 and r["calls"] == 2 for r in lines)   # T_a = 8
    assert s["episodes"] == 2 and s["errors"] == 0 and s["nfe_per_call"] == 3
    assert json.loads(out.read_text())["episodes"] == 2 and s["complete"]
    from ragdp.bundle import load_bundle
    assert s["policy_fingerprint"] == load_bundle(tiny_bundle).policies["edm"].fingerprint
    s = _evaluate(*args, "--episodes", 3, "--resume")
    lines = [json.loads(x) for x in read_lines(records_path(out))]
    assert sorted(r["seed"] for r in lines) == [100000, 100001, 100002]   # only one new
    assert s["episodes"] == 3
    # episodes of another policy (the DDPM one) are not continued with this one
    other = _evaluate_fails(*[("ddpm" if a == "edm" else a) for a in args], "--episodes", 4,
                            "--resume")
    assert other.returncode == 2 and "fingerprint" in other.stderr.splitlines()[-1]
    assert len(read_lines(records_path(out))) == 3


def _rec(seed, success=True):
    return EpisodeRecord(seed=seed, success=success, length=10, score={"success": float(success)},
                         calls=1, call_ms=[1.0], call_info=[{}], wall_s=0.1)


def test_record_sink_keeps_every_episode_when_the_file_is_replaced_under_the_run(tmp_path):
    path = tmp_path / "row.jsonl.gz"
    sink = RecordSink(path, [])
    sink.add(_rec(1))
    stale = path.read_bytes()                     # what a checkout would put back
    sink.add(_rec(2))
    tmp = tmp_path / "other"
    tmp.write_bytes(stale)
    tmp.replace(path)                             # new inode, one record
    sink.add(_rec(3, success=False))
    assert sorted(r.seed for r in read_records(path)) == [1, 2, 3]
    path.write_bytes(b"")                         # truncated in place, same inode
    sink.add(_rec(4))
    assert sorted(r.seed for r in read_records(path)) == [1, 2, 3, 4]
    path.unlink()                                 # removed after the last episode
    sink.sync()
    assert {r.seed: r.success for r in read_records(path)} == {1: True, 2: True, 3: False,
                                                                4: True}


def test_record_sink_appends_and_keeps_what_another_writer_added(tmp_path):
    path = tmp_path / "row.jsonl.gz"
    sink = RecordSink(path, [])
    sink.add(_rec(1))
    lines = read_lines(path)
    assert len(lines) == 1 and json.loads(lines[0])["seed"] == 1
    with open(path, "ab") as f:                   # an unrelated record appended by someone else
        f.write(gzip.compress((json.dumps(_rec(9).to_json()) + "\n").encode()))
    sink.add(_rec(2))
    assert sorted(r.seed for r in read_records(path)) == [1, 2, 9]
    assert gzip.decompress(path.read_bytes()).decode().count("\n") == 3   # plain gzip readers


def test_records_are_compressed_rounded_and_survive_a_torn_tail(tmp_path):
    path = tmp_path / "row.jsonl.gz"
    rec = EpisodeRecord(seed=5, success=True, length=3, score={"coverage": 0.123456789}, calls=1,
                        call_ms=[12.3456789], wall_s=1.23456789,
                        call_info=[{"nfe": 2, "timing_ms": {"total": 3.33333333},
                                    "retrieval": {"distance": 0.1234567891, "step": 3}}])
    sink = RecordSink(path, [])
    sink.add(rec)
    sink.add(_rec(6))
    (back, other) = sorted(read_records(path), key=lambda r: r.seed)
    assert back.call_ms == [12.35] and back.wall_s == 1.235 and other.seed == 6
    assert back.call_info[0]["timing_ms"]["total"] == 3.33
    assert back.call_info[0]["retrieval"] == {"distance": 0.123457, "step": 3}
    assert back.score == {"coverage": 0.123457}
    whole = path.read_bytes()
    path.write_bytes(whole[:-7])                  # a crash in the middle of the last record
    assert [r.seed for r in read_records(path)] == [5]
    path.unlink()                                 # a run recorded before: plain X.jsonl
    (tmp_path / "row.jsonl").write_text(json.dumps(_rec(7).to_json()) + "\n")
    assert [r.seed for r in read_records(path)] == [7]


def test_summary_counts_errors_apart_and_wilson_matches_closed_form():
    ok = EpisodeRecord(1, True, 10, {"success": 1.0}, 2, [5.0, 7.0], [{"nfe": 4}, {"nfe": 4}], 1.0)
    bad = EpisodeRecord(2, False, 0, {}, 0, [], [], 0.0, error="ConnectionError: refused")
    s = summarize([ok, bad])
    assert (s["episodes"], s["errors"], s["successes"]) == (1, 1, 1)
    assert s["nfe_per_call"] == 4 and s["latency_per_action_ms"] == 1.2
    assert "milestones" not in s
    lo, hi = wilson_interval(40, 50)
    assert round(lo, 4) == 0.6696 and round(hi, 4) == 0.8876


def test_summary_gives_the_share_of_episodes_past_each_milestone():
    def rec(seed, grasped, assembled):
        score = {"success": 0.0, "frame_grasped": grasped, "frame_assembled": assembled}
        return EpisodeRecord(seed, False, 700, score, 1, [5.0], [{"nfe": 4}], 1.0)
    s = summarize([rec(1, 1.0, 1.0), rec(2, 1.0, 0.0), rec(3, 0.0, 0.0), rec(4, 1.0, 0.0)])
    assert s["milestones"] == {"frame_grasped": 0.75, "frame_assembled": 0.25}


def test_wilson_interval_always_contains_the_rate_and_is_exact_at_the_edges():
    # At 0 and n successes the closed-form bounds are exactly 0 and 1; a 50/50 sweep row once
    # came out with an upper bound just below 1.0 and crashed the sweep's error-bar plot.
    for n in range(1, 201):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)
        assert wilson_interval(n, n)[1] == 1.0 and wilson_interval(0, n)[0] == 0.0


def test_evaluator_reports_bad_sampling_settings_instead_of_a_broken_pool(tiny_bundle, tmp_path):
    out = subprocess.run([sys.executable, "-m", "envs.evaluate", "--no-progress", "--bundle",
                          str(tiny_bundle), "--task", "square_ph", "--policy", "ddpm",
                          "--sampler", "ragdp-vp", "--leap-ratio", "1.0", "--episodes", "3",
                          "--workers", "1", "--out", str(tmp_path / "e.json")],
                         check=False, capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "leap_ratio must be in [0, 1), got 1.0" in out.stderr.splitlines()[-1]
    assert "BrokenProcessPool" not in out.stderr and not (tmp_path / "e.json").exists()


def test_the_evaluator_parent_process_never_imports_torch():
    code = ("import sys, envs.evaluate as e; info = e.describe('models/square_ph', None);"
            "assert info['policy'] == 'edm', info; assert len(info['fingerprint']) == 64;"
            "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')];"
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
