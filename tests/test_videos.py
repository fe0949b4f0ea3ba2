"""Episode videos and task cameras (issue 33), on the real simulators and real MP4 files.

The writer's files are decoded back with PyAV (frame count and size); Push-T's camera frames
are gym-pusht's own `pixels_agent_pos` frames; the overlay shows what the step's record holds
(a `stalls` field included); demonstrations with camera frames are the same demonstrations,
and envs.to_lerobot writes the frames as LeRobot image features that decode to the same
pixels."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from envs.episode import Chunk, run_episode
from envs.tasks import get_task, make_env
from envs.video import (
    EpisodeVideo,
    VideoConfig,
    draw_overlay,
    overlay_text,
    parse_size,
    read_video,
    request_tag,
)

ROOT = Path(__file__).resolve().parents[1]


def test_pusht_pixels_are_gym_pushts_pixels_agent_pos_frames():
    env = make_env("pusht", cameras={"pixels": (96, 96)})
    ref = gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos",
                   disable_env_checker=True).unwrapped
    obs, (want, _) = env.reset(7), ref.reset(seed=7)
    assert obs["pixels"].shape == (96, 96, 3) and obs["pixels"].dtype == np.uint8
    np.testing.assert_array_equal(obs["pixels"], want["pixels"])
    rng = np.random.default_rng(0)
    for _ in range(4):
        a = rng.uniform(100, 400, 2)
        got, want = env.step(a).obs, ref.step(a)[0]
        np.testing.assert_array_equal(got["pixels"], want["pixels"])
        np.testing.assert_allclose(got["agent_pos"], want["agent_pos"])
    # another size, and the keypoint observation stays as without a camera
    small = make_env("pusht", cameras={"pixels": (48, 64)})
    plain = make_env("pusht")
    o, p = small.reset(3), plain.reset(3)
    assert o["pixels"].shape == (48, 64, 3)
    assert set(p) == {"agent_pos", "environment_state"}
    np.testing.assert_array_equal(o["environment_state"], p["environment_state"])


def test_the_tasks_name_their_cameras_as_robomimic_and_lerobot_do():
    pusht, square = get_task("pusht"), get_task("square_ph")
    assert pusht.camera_keys(["observation.image"]) == {"observation.image": "pixels"}
    assert pusht.camera_size == (96, 96)
    assert square.camera_keys(["observation.images.agentview", "robot0_eye_in_hand_image"]) == {
        "observation.images.agentview": "agentview_image",
        "robot0_eye_in_hand_image": "robot0_eye_in_hand_image"}
    with pytest.raises(ValueError, match=r"needs camera \['observation.images.top'\], which "
                                         r"task 'pusht' does not render \(it renders pixels "
                                         r"\(LeRobot observation.image\)\)"):
        pusht.camera_keys(["observation.images.top"])
    # an image policy may leave a part of the state to its cameras; a state policy may not
    assert list(pusht.observation_index(["observation.state"], {"observation.state": 2},
                                        partial=True)) == [0, 1]
    with pytest.raises(ValueError, match="not each of"):
        pusht.observation_index(["observation.state"], {"observation.state": 2})
    with pytest.raises(ValueError, match="a key twice"):
        pusht.observation_index(["agent_pos", "observation.state"],
                                {"agent_pos": 2, "observation.state": 2}, partial=True)
    with pytest.raises(ValueError, match="renders no camera"):
        make_env("pusht", cameras={"agentview_image": (84, 84)})


def test_the_overlay_shows_the_steps_record_and_a_stalls_field_when_present():
    assert overlay_text({"step": 3, "nfe": 2, "call_ms": 12.345, "timing_ms": {}}) == \
        "step 3  NFE 2  call 12.3 ms"
    assert overlay_text({"step": 9, "call_ms": 1.0, "stalls": 2}) == \
        "step 9  call 1.0 ms  stalls 2"
    frame = np.full((64, 96, 3), 200, np.uint8)
    drawn = draw_overlay(frame, {"step": 1, "nfe": 2})
    assert drawn.shape == frame.shape and drawn.dtype == np.uint8
    assert (drawn[:12] != 200).any() and (drawn[-20:] == 200).all()    # a band on top only
    assert np.array_equal(draw_overlay(frame, {}), frame)
    assert request_tag("pusht-edm", {"sampler": "ragdp-warm", "num_steps": 2,
                                     "start_sigma": 0.5, "base": None}) == \
        "pusht-edm-ragdp-warm-n2-s0.5"
    assert parse_size("240x320") == (240, 320) and parse_size("128") == (128, 128)
    with pytest.raises(ValueError):
        parse_size("12x")


class Scripted:
    """A policy-free act-function: the same target every call, a call info with stalls."""

    def __call__(self, obs, images=None):
        self.images = images
        return Chunk(np.tile([256.0, 256.0], (4, 1)), {"nfe": 1, "stalls": 0})


def test_an_episode_video_has_a_frame_per_step_and_the_reset(tmp_path):
    env = make_env("pusht", cameras={"pixels": (32, 40)}, video_size=(64, 80))
    config = VideoConfig(str(tmp_path), (5,), "pusht", "scripted-test", (64, 80), 10.0)
    video = EpisodeVideo(config, 5)
    act = Scripted()
    rec = run_episode(env, 5, act, n_obs_steps=2, n_action_steps=4, max_steps=10, video=video)
    path = video.close(rec.success)
    assert path.name == "pusht-seed5-failure-scripted-test.mp4"
    assert read_video(path) == (rec.length + 1, 64, 80) == (11, 64, 80)
    assert act.images["pixels"].shape == (2, 3, 32, 40)          # (T_o, C, H, W) uint8
    assert act.images["pixels"].dtype == np.uint8
    assert not list(tmp_path.glob(".*partial"))


@pytest.mark.slow
def test_generated_demos_with_camera_frames_are_the_same_demos(tmp_path):
    def generate(out, *extra):
        subprocess.run([sys.executable, "-m", "envs.generate", "--task", "pusht", "--demos",
                        "2", "--workers", "1", "--seed", "3", "--out", str(out),
                        "--no-progress", *extra], cwd=ROOT, check=True, timeout=300,
                       capture_output=True)
    generate(tmp_path / "plain.hdf5")
    generate(tmp_path / "pixels.hdf5", "--cameras", "pixels", "--camera-size", "48x48")
    with h5py.File(tmp_path / "plain.hdf5") as a, h5py.File(tmp_path / "pixels.hdf5") as b:
        assert sorted(a["data"]) == sorted(b["data"]) == ["demo_0", "demo_1"]
        for demo in a["data"]:
            np.testing.assert_array_equal(a[f"data/{demo}/actions"], b[f"data/{demo}/actions"])
            frames = b[f"data/{demo}/obs/pixels"]
            assert frames.dtype == np.uint8
            assert frames.shape == (len(a[f"data/{demo}/actions"]), 48, 48, 3)
            assert frames.compression == "gzip"
        env_args = json.loads(b["data"].attrs["env_args"])
        assert env_args["cameras"] == {"pixels": [48, 48]}
    bad = subprocess.run([sys.executable, "-m", "envs.generate", "--task", "pusht", "--out",
                          str(tmp_path / "x.hdf5"), "--cameras", "agentview"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "has no camera 'agentview'" in bad.stderr
    assert "Traceback" not in bad.stderr

    # as a LeRobotDataset: observation.image, a PNG per frame that decodes to the same pixels
    from envs.to_lerobot import write
    out = tmp_path / "lerobot"
    summary = write("pusht", tmp_path / "pixels.hdf5", out)
    assert summary["images"] == {"observation.image": {"from": ["pixels"],
                                                       "shape": [48, 48, 3]}}
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["observation.image"] == {
        "dtype": "image", "shape": [48, 48, 3], "names": ["height", "width", "channels"]}
    stats = json.loads((out / "meta" / "stats.json").read_text())["observation.image"]
    table = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    names = json.loads((out / "meta" / "ragdp_source.json").read_text())["episodes"]
    pixels = []
    with h5py.File(tmp_path / "pixels.hdf5") as f:
        for row in table.select(["observation.image", "episode_index", "frame_index"]).to_pylist():
            got = np.asarray(Image.open(io.BytesIO(row["observation.image"]["bytes"])))
            want = f[f"data/{names[row['episode_index']]}/obs/pixels"][row["frame_index"]]
            np.testing.assert_array_equal(got, want)
            pixels.append(want)
    x = np.stack(pixels).reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.asarray(stats["mean"]).reshape(3), x.mean(0), atol=1e-12)
    np.testing.assert_allclose(np.asarray(stats["std"]).reshape(3), x.std(0), atol=1e-12)
    np.testing.assert_allclose(np.asarray(stats["q10"]).reshape(3), np.quantile(x, 0.1, axis=0),
                               atol=1e-12)
    assert np.asarray(stats["max"]).shape == (3, 1, 1)
    plain = write("pusht", tmp_path / "pixels.hdf5", tmp_path / "plain-lr", cameras=False)
    assert plain["images"] == {}
