"""Image policies on the fast runtime: the camera encoders' engines (ragdp/runtime/encoder.py)
give the torch encoder's features and conditions (1e-4) on both fixture image policies (one
camera with a centre crop; two cameras, an encoder each, resize then crop); and each frame is
encoded once (ragdp.vision.FrameFeatures): a session's next call reuses the features of the
frames it already sent, a window that repeats a frame encodes it once, and the actions equal
those of the uncached path. Through a real server the default request (ragdp-warm, a session)
keeps its frames' features with the session and answers as the policy does in process."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from test_convert_lerobot import DATASET, IMAGE_POLICIES, image_checkpoint
from test_service_support import running

from ragdp.bundle import load_bundle
from ragdp.convert import convert
from ragdp.runtime.encoder import TorchEncoder, make_encoder_engine
from ragdp.vision import FrameFeatures, ImagePrevious
from ragdp.warm import Previous
from ragdp_client import HttpTransport
from ragdp_wire import contract as c


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("image_runtime")
    # image_crop's state fits the Push-T dataset (a knowledge base: ragdp-warm); the two-camera
    # policy's does not (no knowledge base)
    return {name: convert(image_checkpoint(root, name), root / name, task=name,
                          data=DATASET if name == "image_crop" else None)
            for name in IMAGE_POLICIES}


def _policy(bundles, name):
    torch.set_num_threads(1)
    return load_bundle(bundles[name]).policies["diffusion"]


def _window(p, rng, frames=None):
    T = p.horizons.n_obs_steps
    obs = np.random.default_rng(9).uniform(-1, 1, (1, T, p.observation.dim)).astype(np.float32)
    if p.kb is not None:
        obs = p.kb.embed.unnormalize(p.kb.keys[:1].reshape(1, T, -1)).astype(np.float32)
    if frames is None:
        frames = {k: rng.integers(0, 256, (T, *s.shape), dtype=np.uint8)
                  for k, s in p.images.items()}
    return obs, {k: v[None] for k, v in frames.items()}


@pytest.mark.parametrize("kind", ["openvino", "onnxruntime", "auto"])
@pytest.mark.parametrize("name", IMAGE_POLICIES)
def test_encoder_engines_give_the_torch_encoders_condition(bundles, tmp_path, name, kind):
    pkg = {"openvino": "openvino", "onnxruntime": "onnxruntime"}.get(kind)
    if pkg and importlib.util.find_spec(pkg) is None:
        pytest.skip(f"{pkg} is not installed")
    p = _policy(bundles, name)
    rng = np.random.default_rng(0)
    obs, images = _window(p, rng)
    batch = {k: np.concatenate([v] * 3) for k, v in images.items()}
    ref = p.condition(np.concatenate([obs] * 3), batch)
    described = p.encoder.use_engines(kind, cache_dir=tmp_path, fingerprint=p.fingerprint,
                                      buckets=(1, 2, 4), strict=True)
    assert len(described) == len(p.encoder.encoders)
    assert all(e.engine is not None for e in p.encoder.encoders)
    out = p.condition(np.concatenate([obs] * 3), batch)     # 6 frames: above the top bucket
    assert float((out - ref).abs().max()) <= 1e-4 * max(1.0, float(ref.abs().max()))
    # the export and the auto table are cached: a second build measures nothing
    again = make_encoder_engine(p.encoder.encoders[0], kind, cache_dir=tmp_path,
                                fingerprint=p.fingerprint, buckets=(1, 2, 4), strict=True)
    if kind == "auto":
        assert again.from_cache


@pytest.mark.slow
def test_use_backend_builds_the_encoder_engines_too(bundles, tmp_path):
    p = _policy(bundles, "image_crop")
    d = p.use_backend("auto", cache_dir=tmp_path, buckets=(1, 4))
    assert [e["kind"] for e in d["encoder"]] == ["auto"]
    assert sorted(map(int, d["encoder"][0]["table"])) == [1, 2, 8]   # frames: 1, T_o, 4 T_o
    p.use_backend("eager")                    # the reference everywhere again
    assert all(e.engine is None for e in p.encoder.encoders)


class Counting(TorchEncoder):
    """The torch encoder, counting the frames it is given."""

    def __init__(self, rgb):
        super().__init__(rgb)
        self.frames = 0

    def __call__(self, x):
        self.frames += len(x)
        return super().__call__(x)


def _count(p) -> list[Counting]:
    counters = [Counting(e) for e in p.encoder.encoders]
    for e, counter in zip(p.encoder.encoders, counters):
        e.engine = counter
    return counters


@pytest.mark.parametrize("name", IMAGE_POLICIES)
@pytest.mark.parametrize("sampler", ["ddim", "ragdp-warm"])
def test_each_frame_is_encoded_once_and_the_actions_equal_the_uncached_path(bundles, name,
                                                                            sampler):
    """An episode's windows as a robot that calls at every step sends them: the first repeats
    its first frame T_o times, each later one shares T_o - 1 frames with the one before."""
    p = _policy(bundles, name)
    if sampler not in p.samplers:
        pytest.skip(f"{name} has no knowledge base: no {sampler}")
    counters = _count(p)
    T = p.horizons.n_obs_steps
    plan = p.plan(sampler=sampler, num_steps=3) if sampler == "ddim" else p.plan()
    rng = np.random.default_rng(1)
    stream = {k: rng.integers(0, 256, (6, *s.shape), dtype=np.uint8) for k, s in p.images.items()}
    cams = len(p.images)
    previous = plain = None
    for step in range(4):
        idx = [max(0, step - T + 1 + j) for j in range(T)]        # edge-padded at the start
        obs, images = _window(p, rng, {k: v[idx] for k, v in stream.items()})
        before = sum(c.frames for c in counters)
        cached = p.act(obs, plan, [step], previous=[previous], images=images)
        encoded = sum(c.frames for c in counters) - before
        # the first window: its first frame once; later ones: only the new frame, per camera
        assert encoded == cams
        uncached = p.act(obs, plan, [step], previous=[plain], images=images)  # nothing reused
        assert sum(c.frames for c in counters) - before - encoded == \
            len(set(idx)) * cams                                    # (one window: deduplicated)
        np.testing.assert_allclose(cached.actions, uncached.actions, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(cached.chunks, uncached.chunks, rtol=1e-6, atol=1e-5)
        # and against the module's own full-window path (no FrameFeatures at all)
        ref = p.condition(obs, images)
        frames = FrameFeatures.of(images, list(p.images), None)
        assert float((p._condition(obs, p.check_images(images, 1), frames) - ref).abs().max()) \
            <= 1e-6 * max(1.0, float(ref.abs().max()))
        previous = cached.previous[0]
        assert isinstance(previous, ImagePrevious) and len(previous.frames) == len(set(idx)) * cams
        plain = Previous(previous.chunk, previous.key)


def test_the_cache_never_reuses_another_frames_features(bundles):
    """A previous call's features are keyed by the frames' bytes: a changed pixel is encoded."""
    p = _policy(bundles, "image_crop")
    counters = _count(p)
    rng = np.random.default_rng(2)
    obs, images = _window(p, rng)
    first = p.act(obs, p.plan(sampler="ddim", num_steps=2), [0], images=images)
    changed = {k: v.copy() for k, v in images.items()}
    changed["observation.image"][0, 1, 0, 0, 0] ^= 1
    before = counters[0].frames
    r = p.act(obs, p.plan(sampler="ddim", num_steps=2), [0], previous=first.previous,
              images=changed)
    assert counters[0].frames - before == 1        # the unchanged frame reused, the other not
    fresh = p.act(obs, p.plan(sampler="ddim", num_steps=2), [0], images=changed)
    np.testing.assert_allclose(r.actions, fresh.actions, rtol=1e-6, atol=1e-5)


def test_a_served_session_keeps_its_frames_features(bundles):
    """The default request (ragdp-warm) with a session: the session holds the frames'
    features, the next call reuses them, and the answer is the policy's own in process."""
    bundle = bundles["image_crop"]
    p = _policy(bundles, "image_crop")
    rng = np.random.default_rng(3)
    T = p.horizons.n_obs_steps
    stream = rng.integers(0, 256, (T + 1, *p.images["observation.image"].shape), dtype=np.uint8)
    obs = p.kb.embed.unnormalize(p.kb.keys[:1].reshape(1, T, -1)).astype(np.float32)[0]
    with running(bundle, max_body_bytes=8 << 20) as srv:
        http = HttpTransport(srv.http_url)
        try:
            answers = [http.act(c.ActRequest(observation=obs, seed=5, session="robot-1",
                                             reset=i == 0,
                                             images={"observation.image": stream[i:i + T]}))
                       for i in range(2)]
        finally:
            http.close()
        store = srv.service.sessions
        kept = store.get(store.key("robot-1", answers[1].policy, "@127.0.0.1"))
    assert isinstance(kept, ImagePrevious) and len(kept.frames) == T
    first = p.act(obs[None], p.plan(), [5], images={"observation.image": stream[None, :T]})
    second = p.act(obs[None], p.plan(), [5], previous=first.previous,
                   images={"observation.image": stream[None, 1:T + 1]})
    assert answers[1].start == second.starts[0]
    np.testing.assert_allclose(answers[1].actions, second.actions[0], rtol=1e-6, atol=1e-5)


@pytest.mark.slow
def test_bench_runtime_large_runs_on_a_small_image_policy(bundles, tmp_path):
    """bench.runtime_large's sections on the fixture image policy (the real run takes LeRobot's
    default size): it writes its table and targets."""
    import json
    import shutil

    from bench import runtime_large
    shutil.copytree(bundles["image_crop"], tmp_path / "img" / "bundle")
    out = tmp_path / "large.json"
    assert runtime_large.main(["--dir", str(tmp_path / "img"), "--rounds", "1", "--batches", "1",
                               "4", "--skip", "errors", "lerobot", "--out", str(out),
                               "--cache-dir", str(tmp_path / "cache")]) == 0
    r = json.loads(out.read_text())
    backends = {(x["backend"], x["batch"]) for x in r["forward"]}
    assert {("openvino", 1), ("onnxruntime", 4), ("auto", 1), ("openvino-int8", 1)} <= backends
    assert all(x["floor_ms"] > 0 and x["weight_bytes"] > 0 for x in r["forward"])
    assert {"default, auto (f32), frames new", "default, auto (f32), older frame cached",
            "ddim-10, eager"} <= set(r["calls"])
    assert {x["engine"] for x in r["encoder"]} == {"torch", "openvino", "onnxruntime"}
    assert r["probe"]["bandwidth_gbs"] > 0 and "f32_batch1_best" in r["targets"]
