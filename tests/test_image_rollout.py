"""Image policies rolled out on our tasks (issue 33): LeRobot image DiffusionPolicies with the
tasks' camera features (fixtures written by LeRobot 0.4.4, scripts/lerobot_camera_fixtures.py;
random weights), converted, served on loopback ports, and driven by `client.rollout` on the
real simulators with the cameras rendered, over HTTP and gRPC, with videos."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_convert_lerobot import DATASET, image_checkpoint
from test_service_support import running

from client.rollout import RemoteAct, policy_cameras
from envs.evaluate import InProcessPolicy
from envs.runner import read_records
from envs.tasks import make_env
from envs.video import read_video
from ragdp.convert import convert
from ragdp.errors import ConfigError
from ragdp_client import HttpTransport
from ragdp_wire.contract import SamplingRequest

ROOT = Path(__file__).resolve().parents[1]
PUSHT, SQUARE = "pusht-diffusion", "square_ph-diffusion"


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("camera_policies")
    return {"pusht": convert(image_checkpoint(root, "image_pusht"), root / "pusht", data=DATASET,
                             task="pusht"),
            "square_ph": convert(image_checkpoint(root, "image_square"), root / "square",
                                 task="square_ph")}


@pytest.fixture(scope="module")
def server(bundles):
    with running(bundles["pusht"], bundles_extra=(bundles["square_ph"],)) as srv:
        yield srv


def listed(server, name):
    http = HttpTransport(server.http_url)
    try:
        return next(p for p in http.policies() if p.name == name)
    finally:
        http.close()


def rollout(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "client.rollout", "--no-progress",
                           *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def test_the_listing_asks_for_the_tasks_cameras(server):
    assert listed(server, PUSHT).image_shapes == {"observation.image": [3, 96, 96]}
    assert listed(server, PUSHT).observation_keys == ["observation.state"]
    square = listed(server, SQUARE)
    assert square.image_shapes == {"observation.images.agentview": [3, 84, 84]}
    cameras, env = policy_cameras(square, "square_ph")
    assert cameras == {"observation.images.agentview": "agentview_image"}
    assert env.cameras == (("agentview_image", (84, 84)),)
    top = dataclasses.replace(listed(server, PUSHT),
                              image_shapes={"observation.images.top": [3, 96, 96]})
    with pytest.raises(ConfigError, match=r"policy 'pusht-diffusion' needs camera "
                                          r"\['observation.images.top'\], which task 'pusht' "
                                          r"does not render \(it renders pixels"):
        policy_cameras(top, "pusht")


def test_the_frames_the_rollout_sends_give_the_policys_own_actions(server, bundles):
    """The task's camera frames, sent by the rollout's act-function over HTTP and gRPC, get
    the actions the bundle gives in process on the same frames (the policy's own)."""
    env = make_env("pusht", cameras={"pixels": (96, 96)})
    obs = env.reset(100000)
    window = np.stack([env.spec.flatten_obs(obs)] * 2).astype(np.float32)
    images = {"pixels": np.stack([obs["pixels"]] * 2).transpose(0, 3, 1, 2)}
    info = listed(server, PUSHT)
    request = SamplingRequest(sampler="ddim", num_steps=10)
    index = tuple(range(2))                              # observation.state = agent_pos
    own = InProcessPolicy(str(bundles["pusht"]), "diffusion", request, backend="eager",
                          index=index, cameras={"observation.image": "pixels"})
    own.begin_episode(100000)
    want = own(window, images=images).actions
    for url in (server.http_url, f"grpc://{server.grpc_target}"):
        act = RemoteAct(url, None, 30.0, 20.0, info.name, request, index=index,
                        cameras=policy_cameras(info, "pusht")[0])
        act.begin_episode(100000)
        got = act(window, images=images).actions
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-3)     # pixels, up to ~500
        blank = act(window, images={"pixels": np.zeros_like(images["pixels"])}).actions
        assert not np.allclose(blank, got, atol=1e-2)               # the frames matter


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_an_image_policy_rolls_out_on_pusht_with_videos(server, tmp_path, transport):
    url = server.http_url if transport == "http" else f"grpc://{server.grpc_target}"
    out, videos = tmp_path / "run.json", tmp_path / "videos"
    r = rollout("--task", "pusht", "--policy", PUSHT, "--server", url, "--episodes", 3,
                "--max-steps", 20, "--num-envs", 1, "--video", videos, "--video-episodes", 2,
                "--video-size", "64x80", "--out", out)
    assert r.returncode == 0, r.stderr
    summary = json.loads(out.read_text())
    assert summary["episodes"] == 3 and summary["errors"] == 0
    assert summary["sampler"] == "ragdp-warm"       # its default request (knowledge base)
    records = {rec.seed: rec for rec in read_records(out.with_suffix(".jsonl.gz"))}
    assert len(summary["videos"]) == 2
    for path, seed in zip(summary["videos"], (100000, 100001)):
        rec = records[seed]
        name = Path(path).name
        assert name.startswith(f"pusht-seed{seed}-{'success' if rec.success else 'failure'}-"
                               f"{PUSHT}-ragdp-warm-n2-")
        assert read_video(path) == (rec.length + 1, 64, 80)
    assert sorted(p.name for p in videos.iterdir()) == sorted(Path(p).name
                                                              for p in summary["videos"])
    # the same seeds without --video: the same episodes (rendering changes no number)
    plain = tmp_path / "plain.json"
    r = rollout("--task", "pusht", "--policy", PUSHT, "--server", url, "--episodes", 3,
                "--max-steps", 20, "--num-envs", 1, "--out", plain)
    assert r.returncode == 0, r.stderr
    again = {rec.seed: rec for rec in read_records(plain.with_suffix(".jsonl.gz"))}
    assert "videos" not in json.loads(plain.read_text())
    for seed, rec in records.items():
        assert (again[seed].length, again[seed].success, again[seed].calls) == \
            (rec.length, rec.success, rec.calls)
        assert again[seed].score["coverage"] == pytest.approx(rec.score["coverage"], abs=1e-4)


@pytest.mark.slow
def test_a_robosuite_image_policy_rolls_out_on_square_with_videos(server, tmp_path):
    """robosuite renders the agentview camera offscreen (MUJOCO_GL=egl, set by the env where
    the tests' `disable` is) for the policy and the video, over both transports."""
    for url in (server.http_url, f"grpc://{server.grpc_target}"):
        out, videos = tmp_path / f"{url[:4]}.json", tmp_path / f"videos-{url[:4]}"
        r = rollout("--task", "square_ph", "--server", url, "--policy", SQUARE, "--episodes",
                    1, "--max-steps", 12, "--num-envs", 1, "--video", videos, "--video-size",
                    "64x64", "--out", out)
        assert r.returncode == 0, r.stderr
        summary = json.loads(out.read_text())
        assert summary["episodes"] == 1 and summary["errors"] == 0
        (rec,) = read_records(out.with_suffix(".jsonl.gz"))
        assert rec.length == 12 and rec.calls == 2                  # 8 actions per chunk
        (video,) = summary["videos"]
        assert Path(video).name == f"square_ph-seed100000-failure-{SQUARE}-ddim-n10-r0-" \
                                   f"base-ddim.mp4"
        assert read_video(video) == (13, 64, 64)


@pytest.mark.slow
def test_the_evaluator_and_the_sweep_record_videos_of_an_image_policy(server, bundles, tmp_path):
    """envs.evaluate feeds the bundle the task's frames in process; client.sweep passes --video
    to each configuration's rollout (its request in the file names)."""
    r = subprocess.run([sys.executable, "-m", "envs.evaluate", "--bundle", str(bundles["pusht"]),
                        "--task", "pusht", "--episodes", "2", "--workers", "1", "--max-steps",
                        "16", "--backend", "eager", "--video", str(tmp_path / "eval"),
                        "--video-episodes", "1", "--video-size", "64", "--no-progress",
                        "--out", str(tmp_path / "eval.json")], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["episodes"] == 2 and summary["errors"] == 0
    (video,) = summary["videos"]
    assert Path(video).name.startswith("pusht-seed100000-failure-diffusion-ragdp-warm-n2-")
    assert read_video(video) == (17, 64, 64)
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps([{"name": "ddim-2", "policy": PUSHT, "sampler": "ddim",
                                 "num_steps": 2}]))
    r = subprocess.run([sys.executable, "-m", "client.sweep", "--task", "pusht", "--grid",
                        str(grid), "--server", server.http_url, "--episodes", "2", "--num-envs",
                        "1", "--max-steps", "8", "--video", str(tmp_path / "sweep"),
                        "--video-episodes", "2", "--video-size", "64", "--no-progress",
                        "--out", str(tmp_path / "sweep-out")], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "sweep").iterdir())
    assert names == [f"pusht-seed{s}-failure-{PUSHT}-ddim-n2-r0-base-ddim.mp4"
                     for s in (100000, 100001)]
