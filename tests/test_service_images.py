"""Image policies served: converted LeRobot image policies (the fixtures', ResNet-18 trunk put
back) behind a real server on loopback ports. The same request with camera frames over HTTP
(nested integers or base64 PNG) and gRPC (uint8 Tensor8) gets identical answers, the policy's
own; frames that do not fit the policy, are over the limits or do not decode are refused with
422 / INVALID_ARGUMENT and a message naming the camera and the frame."""

from __future__ import annotations

import base64
import dataclasses
import io
import re

import grpc
import httpx
import numpy as np
import pytest
from PIL import Image
from test_convert_lerobot import DATASET, FIXTURES, image_checkpoint
from test_service_support import comparable, running, stub

from ragdp.convert import convert
from ragdp_client import GrpcTransport, HttpTransport, RemotePolicy
from ragdp_wire import contract as c
from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.wire import array_to_tensor
from service.config import Settings
from service.images import ImageLimits
from service.requests import prepare

CAM, TWO, STATE = "cam-diffusion", "two-diffusion", "state-diffusion"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("served")
    cam = convert(image_checkpoint(root, "image_crop"), root / "cam", data=DATASET, task="cam")
    two = convert(image_checkpoint(root, "image_2cam_resize"), root / "two", task="two")
    state = convert(FIXTURES / "eps_cos_ddim" / "checkpoint", root / "state", task="state")
    with running(cam, bundles_extra=(two, state), max_body_bytes=8 << 20) as srv:
        yield srv


@pytest.fixture(scope="module")
def transports(server):
    http, grpc_ = HttpTransport(server.http_url), GrpcTransport(server.grpc_target)
    yield http, grpc_
    http.close()
    grpc_.close()


def inputs(info: c.PolicyInfo, seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (info.n_obs_steps, info.obs_dim)).astype(np.float32)
    return obs, {k: rng.integers(0, 256, (info.n_obs_steps, *s), dtype=np.uint8)
                 for k, s in info.image_shapes.items()}


def png(frame: np.ndarray, fmt: str = "PNG") -> str:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0))).save(buf, fmt)
    return base64.b64encode(buf.getvalue()).decode()


def test_listing_shows_the_image_shapes(transports):
    http, grpc_ = transports
    assert http.policies() == grpc_.policies()
    shapes = {p.name: p.image_shapes for p in http.policies()}
    assert shapes == {CAM: {"observation.image": [3, 40, 48]},
                      TWO: {"observation.images.left": [3, 36, 44],
                            "observation.images.right": [3, 36, 44]},
                      STATE: {}}


@pytest.mark.parametrize("name, sampler, steps, leap", [
    (CAM, None, None, None), (CAM, "ragdp-vp", 20, 0.5), (CAM, "ddpm", 5, None),
    (TWO, None, None, None)])
def test_an_image_request_answers_identically_on_both_transports(server, transports, name,
                                                                  sampler, steps, leap):
    http, grpc_ = transports
    info = next(p for p in http.policies() if p.name == name)
    obs, images = inputs(info, seed=len(name) + (steps or 0))
    req = c.ActRequest(observation=obs, images=images, policy=name, sampler=sampler,
                       num_steps=steps, leap_ratio=leap, seed=11, return_chunk=True)
    as_png = dataclasses.replace(req, images={k: [png(f) for f in v] for k, v in images.items()})
    a, b, p = http.act(req), grpc_.act(req), http.act(as_png)
    assert comparable(a) == comparable(b) == comparable(p)
    assert (a.retrieval is not None) == a.sampler.startswith("ragdp")
    # the policy's own answer (in this thread: equal up to float rounding across threads)
    policy = server.service.registry.lookup(name).policy
    plan = policy.plan(sampler=sampler, num_steps=steps, leap_ratio=leap)
    own = policy.act(obs[None], plan, [11],
                     images={k: v[None] for k, v in images.items()})
    np.testing.assert_allclose(a.chunk, own.chunks[0], rtol=0, atol=1e-5)
    # lossy JPEG and a data URL are accepted too
    jpeg = dataclasses.replace(req, images={
        k: [f"data:image/jpeg;base64,{png(f, 'JPEG')}" for f in v] for k, v in images.items()})
    assert np.isfinite(http.act(jpeg).actions).all()


def test_the_robot_client_sends_images_without_pillow_on_both_transports(server, transports):
    info = next(p for p in transports[0].policies() if p.name == TWO)
    obs, images = inputs(info, seed=3)
    want = transports[1].act(c.ActRequest(observation=obs, images=images, policy=TWO,
                                          seed=5)).actions
    for url in (server.http_url, f"grpc://{server.grpc_target}"):
        with RemotePolicy(url, policy=TWO) as robot:
            assert np.array_equal(robot.act(obs, seed=5, images=images), want)


def _refusals(info: c.PolicyInfo) -> list[tuple[str, dict | None, str]]:
    """(what, HTTP `images`, words of the message)."""
    obs, images = inputs(info, seed=0)
    key = next(iter(images))
    win = images[key]
    noisy = np.random.default_rng(1).integers(0, 256, (3, 600, 600), dtype=np.uint8)
    big = np.zeros((3, 1100, 1000), np.uint8)
    return [
        ("no images", None, "images: required"),
        ("unknown camera", {key: win.tolist(), "cam9": win.tolist()},
         r"unknown camera\(s\) \['cam9'\]"),
        ("wrong shape", {key: win[:, :, :, :47].tolist()},
         rf"images\['{key}'\]\[0\]: must be C x H x W = 3 x 40 x 48, got shape \(3, 40, 47\)"),
        ("one frame", {key: win[:1].tolist()}, "must be 2 frames"),
        ("out of range", {key: (win.astype(int) + 200).tolist()}, r"in \[0, 255\]"),
        ("not integers", {key: (win / 255).tolist()}, "valid integer"),
        ("too many pixels", {key: [png(big), png(win[1])]},
         rf"images\['{key}'\]\[0\]: 1100 x 1000 = 1100000 pixels, over the server's limit"),
        ("too many bytes", {key: [png(win[0]), png(noisy)]},
         rf"images\['{key}'\]\[1\]: over the {c.MAX_IMAGE_BYTES}-byte limit"),
        ("not base64", {key: ["%%% not base64", png(win[1])]}, "not valid base64"),
        ("not an image", {key: [base64.b64encode(b"GIF89a, not really").decode(),
                                png(win[1])]}, "not a PNG or JPEG image"),
        ("another size", {key: [png(win[0][:, :20]), png(win[1])]},
         r"a 48 x 20 \(W x H\) image, the policy takes C x H x W = 3 x 40 x 48"),
    ]


def test_bad_images_are_refused_over_http_with_422(server, transports):
    info = next(p for p in transports[0].policies() if p.name == CAM)
    obs, _ = inputs(info, seed=0)
    with httpx.Client(base_url=server.http_url, timeout=60) as client:
        for what, images, words in _refusals(info):
            body = {"observation": obs.tolist(), "policy": CAM}
            if images is not None:
                body["images"] = images
            r = client.post("/act", json=body)
            assert r.status_code == 422, (what, r.text)
            assert r.json()["code"] == "invalid_argument", what
            assert re.search(words, r.json()["detail"]), (what, r.json()["detail"])
        state_obs = np.zeros((2, 7), np.float32).tolist()
        r = client.post("/act", json={"observation": state_obs, "policy": STATE,
                                      "images": {"cam": [[[[0]]]] * 2}})
        assert r.status_code == 422 and "observes no images" in r.json()["detail"]


def test_bad_images_are_refused_over_grpc_with_invalid_argument(server, transports):
    info = next(p for p in transports[0].policies() if p.name == CAM)
    obs, images = inputs(info, seed=0)
    key = next(iter(images))
    channel, s = stub(server.grpc_target)

    def refused(tensor: pb.Tensor8 | None) -> str:
        msg = pb.ActRequest(policy=CAM, flat=array_to_tensor(obs))
        if tensor is not None:
            msg.images[key].CopyFrom(tensor)
        with pytest.raises(grpc.RpcError) as e:
            s.Act(msg, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(e.value.trailing_metadata())[c.ERROR_CODE_KEY] == "invalid_argument"
        return e.value.details()

    def t8(a: np.ndarray) -> pb.Tensor8:
        return pb.Tensor8(shape=list(a.shape), data=np.ascontiguousarray(a).tobytes())

    try:
        assert "images: required" in refused(None)
        assert "must be 2 frames of C x H x W = 3 x 40 x 48, got shape (2, 3, 40, 47)" in \
            refused(t8(images[key][..., :47]))
        assert "over the server's limit of 1048576 per frame" in \
            refused(t8(np.zeros((2, 1, 1025, 1024), np.uint8)))
        assert "needs 11520 bytes, got 5" in \
            refused(pb.Tensor8(shape=[2, 3, 40, 48], data=b"12345"))
        assert "(T_o, C, H, W)" in refused(pb.Tensor8(shape=[3, 40, 48], data=b"\0" * 5760))
    finally:
        channel.close()


def test_image_limits_are_the_settings_and_bound_every_frame(server, transports):
    assert ImageLimits.of(Settings()) == ImageLimits(c.MAX_IMAGE_PIXELS, c.MAX_IMAGE_BYTES)
    info = next(p for p in transports[0].policies() if p.name == CAM)
    obs, images = inputs(info, seed=0)
    registry = server.service.registry
    req = c.ActRequest(observation=obs, images=images, policy=CAM)
    assert prepare(registry, req).images["observation.image"].shape == (2, 3, 40, 48)
    with pytest.raises(Exception, match="40 x 48 = 1920 pixels, over the server's limit of 1000"):
        prepare(registry, req, limits=ImageLimits(max_pixels=1000))
    as_png = dataclasses.replace(req, images={k: [png(f) for f in v] for k, v in images.items()})
    with pytest.raises(Exception, match="over the 100-byte limit"):
        prepare(registry, as_png, limits=ImageLimits(max_bytes=100))


def bomb_png(width: int, height: int) -> str:
    """A small PNG whose header claims width x height pixels (a decompression bomb)."""
    import struct
    import zlib
    buf = io.BytesIO()
    Image.new("L", (4, 4)).save(buf, "PNG")
    raw = bytearray(buf.getvalue())
    ihdr = raw.index(b"IHDR")
    raw[ihdr + 4:ihdr + 12] = struct.pack(">II", width, height)
    raw[ihdr + 17:ihdr + 21] = struct.pack(">I", zlib.crc32(bytes(raw[ihdr:ihdr + 17])))
    return base64.b64encode(bytes(raw)).decode()


def test_a_decompression_bomb_png_is_422_not_500(server, transports):
    info = next(p for p in transports[0].policies() if p.name == CAM)
    obs, images = inputs(info, seed=0)
    key = next(iter(images))
    # 13 400 x 13 400 trips Pillow's own error, 10 000 x 10 000 its warning: both before our
    # pixel check could read the size
    for side in (13_400, 10_000):
        frames = [bomb_png(side, side)] * info.n_obs_steps
        r = httpx.post(f"{server.http_url}/act", timeout=60, json={
            "observation": obs.tolist(), "policy": CAM, "images": {**{
                k: [png(f) for f in v] for k, v in images.items()}, key: frames}})
        assert r.status_code == 422, r.text
        assert r.json()["code"] == "invalid_argument"
        assert "decompression bomb" in r.json()["detail"] and key in r.json()["detail"]
