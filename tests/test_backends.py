"""Denoiser backends (ragdp/runtime): every backend equals eager to 1e-4 on the shipped bundles'
policies at batch 1, 4 and 16; the FiLM split is exact; caches are keyed and checked; a backend
that cannot be built falls back to eager with one log line; `auto` picks per batch bucket."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bench import runtime
from ragdp.bundle import load_bundle
from ragdp.noise import VENoiseModel, VPNoiseModel
from ragdp.runtime import BackendError, BackendUnavailable, make_backend
from ragdp.runtime.eager import EagerBackend
from ragdp.runtime.film import FilmSplit
from ragdp.sampling import RowNoise, make_plan, run_plan
from ragdp.unet import ConditionalUnet1D, preset_config

MODELS = Path(__file__).resolve().parent.parent / "models"
BUNDLES = ("square_ph", "pusht")
TOL = 1e-4
PACKAGES = {"onnxruntime": "onnxruntime", "openvino": "openvino",
            "openvino_matmul": "openvino"}


def _needs(kind: str) -> None:
    pkg = PACKAGES.get(kind)
    if pkg and importlib.util.find_spec(pkg) is None:
        pytest.skip(f"{pkg} is not installed (pip install 'ragdp[fast]')")


KINDS = ["torch", "onnxruntime", "openvino", "openvino_matmul",
         pytest.param("compile", marks=pytest.mark.slow)]


@pytest.fixture(scope="module")
def policies():
    torch.set_num_threads(1)
    return {(b, name): p for b in BUNDLES
            for name, p in load_bundle(MODELS / b).policies.items()}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("runtime-cache")


_built: dict = {}


def _backend(policies, cache, bundle, name, kind):
    key = (bundle, name, kind)
    if key not in _built:
        p = policies[(bundle, name)]
        _built[key] = make_backend(p.net, kind, horizon=p.horizons.horizon, cache_dir=cache,
                                   fingerprint=p.fingerprint, strict=True)
    return _built[key]


def _inputs(policy, batch: int, seed: int = 0):
    """Network inputs as the samplers produce them: unit-scale samples, step inputs over the
    model's range, conditions from the bundle's own observation windows."""
    g = torch.Generator().manual_seed(seed + batch)
    kb = policy.kb
    idx = torch.randint(0, len(kb), (batch,), generator=g).numpy()
    raw = kb.embed.unnormalize(kb.keys[idx].reshape(batch, policy.horizons.n_obs_steps, -1))
    cond = torch.as_tensor(policy.obs_norm.normalize(np.asarray(raw, np.float32))
                           .reshape(batch, -1), dtype=torch.float32)
    sample = torch.randn(batch, policy.horizons.horizon, policy.action_dim, generator=g)
    if policy.noise_model.kind == "vp":
        step = torch.rand(batch, generator=g) * 99
    else:
        lo, hi = np.log(0.002) / 4, np.log(80.0) / 4
        step = lo + torch.rand(batch, generator=g) * (hi - lo)
    return sample, step, cond


def _shipped_cases() -> list:
    """Every engine on both Square policies (whose builds the later tests reuse); Push-T's
    (another observation and action size, the same engines) in the slow run, but for the one
    build a later test reuses (edm, openvino): fewer engine builds in the default run."""
    out = []
    for kind in KINDS:
        marks = list(getattr(kind, "marks", ()))
        kind = getattr(kind, "values", (kind,))[0]
        for bundle in BUNDLES:
            for name in ("ddpm", "edm"):
                slow = bundle != "square_ph" and (name, kind) != ("edm", "openvino")
                out.append(pytest.param(name, bundle, kind, id=f"{name}-{bundle}-{kind}",
                                        marks=marks + ([pytest.mark.slow] if slow else [])))
    return out


@pytest.mark.parametrize("name,bundle,kind", _shipped_cases())
def test_backend_equals_eager_on_shipped_policies(policies, cache, bundle, name, kind):
    _needs(kind)
    policy = policies[(bundle, name)]
    backend = _backend(policies, cache, bundle, name, kind)
    assert backend.kind == kind
    for batch in (1, 4, 16):
        sample, step, cond = _inputs(policy, batch)
        with torch.inference_mode():
            ref = policy.net(sample, step, cond)
            ctx = backend.prepare(cond)
            out = backend.forward(sample, step, ctx)
            # the same step for every row (as the samplers pass it): the cached step terms
            same = step[:1].expand(batch)
            ref_same = policy.net(sample, same, cond)
            out_same = backend.forward(sample, same, ctx)
            out_again = backend.forward(sample, same, ctx)
        assert out.shape == ref.shape and out.dtype == torch.float32
        assert float((out - ref).abs().max()) <= TOL, (kind, bundle, name, batch)
        assert float((out_same - ref_same).abs().max()) <= TOL, (kind, bundle, name, batch)
        torch.testing.assert_close(out_again, out_same, rtol=0, atol=0)


@pytest.mark.parametrize("kind", ["torch", "onnxruntime", "openvino", "openvino_matmul"])
def test_a_whole_sampling_run_through_a_backend_equals_eager(policies, cache, kind):
    """noise_model.denoiser(backend.bind(cond), cond): how Policy.act runs a backend."""
    _needs(kind)
    for name, sampler in (("edm", "dpmpp"), ("ddpm", "ddim")):
        policy = policies[("square_ph", name)]
        backend = _backend(policies, cache, "square_ph", name, kind)
        model = policy.noise_model
        plan = make_plan(model, sampler=sampler, num_steps=10)
        _, _, cond = _inputs(policy, 4)
        shape = (policy.horizons.horizon, policy.action_dim)
        with torch.inference_mode():
            ref = run_plan(plan, model, model.denoiser(policy.net, cond), RowNoise(range(4), shape))
            out = run_plan(plan, model, model.denoiser(backend.bind(cond), cond),
                           RowNoise(range(4), shape))
        assert out.nfe == ref.nfe == 10
        assert float((out.x - ref.x).abs().max()) <= 1e-4, (kind, name)


def test_film_split_is_exact_and_leaves_the_weights_alone(policies):
    net = policies[("square_ph", "edm")].net
    keys = list(net.state_dict())
    split = FilmSplit(net)
    sample, step, cond = _inputs(policies[("square_ph", "edm")], 5)
    with torch.inference_mode():
        c = torch.cat([net.step_encoder(step), cond], dim=-1)
        films = [b.film(c) for b in net.film_blocks()]
        # forward_with_film with the blocks' own FiLM terms is forward, bit for bit
        assert torch.equal(net.forward_with_film(sample, films), net(sample, step, cond))
        ours = split.films(step, cond)
    assert ours.shape == (5, sum(f.shape[1] for f in films)) == (5, split.dim)
    torch.testing.assert_close(ours, torch.cat(films, dim=1), rtol=0, atol=2e-5)
    assert list(net.state_dict()) == keys


@pytest.mark.parametrize("kind", ["torch", "onnxruntime", "openvino",
                                  pytest.param("openvino_matmul", marks=pytest.mark.slow)])
@pytest.mark.parametrize("variant", ["ctm_student", "bias_only_film"])
def test_backends_cover_the_network_options(kind, variant, tmp_path):
    """A CTM student's second step input (target) and FiLM without scale."""
    _needs(kind)
    torch.manual_seed(0)
    cfg = preset_config("tiny", input_dim=3, cond_dim=10)
    opts = {"ctm_student": {"target_step": True}, "bias_only_film": {"cond_predict_scale": False}}
    net = ConditionalUnet1D(dataclasses.replace(cfg, **opts[variant])).eval()
    if net.target_encoder is not None:   # a trained student's target layer is not zero
        torch.nn.init.normal_(net.target_encoder[-1].weight, std=0.1)
    backend = make_backend(net, kind, horizon=8, cache_dir=tmp_path, strict=True)
    for batch in (1, 3):
        x, cond = torch.randn(batch, 8, 3), torch.randn(batch, 10)
        step = torch.full((batch,), 0.7)
        target = torch.full((batch,), -1.3) if variant == "ctm_student" else None
        extra = () if target is None else (target,)
        with torch.inference_mode():
            ref = net(x, step, cond, *extra)
            out = backend.bind(cond)(x, step, cond, target)
        assert float((out - ref).abs().max()) <= TOL
    if variant == "ctm_student":
        with pytest.raises(ValueError, match="needs a target step"):
            backend(x, step, cond)


def test_openvino_matmul_compiles_the_matmul_form_in_f32(policies, cache):
    """`openvino_matmul`: the same engine on the trunk's matrix-product form (FullyConnected
    kernels), f32 unless asked; `openvino` keeps the convolutions. Both equal eager (above)."""
    _needs("openvino")
    mm = _backend(policies, cache, "square_ph", "edm", "openvino_matmul")
    conv = _backend(policies, cache, "square_ph", "edm", "openvino")
    assert (mm.kind, mm.precision, mm.describe()["form"]) == ("openvino_matmul", "f32", "matmul")
    assert mm.config["INFERENCE_PRECISION_HINT"] == "f32"
    assert (conv.kind, conv.describe()["form"]) == ("openvino", "conv")


def test_openvino_pads_to_its_buckets_and_chunks_large_batches(policies, cache):
    _needs("openvino")
    policy = policies[("pusht", "edm")]
    backend = _backend(policies, cache, "pusht", "edm", "openvino")
    for batch in (3, 20, 37):
        sample, step, cond = _inputs(policy, batch)
        with torch.inference_mode():
            ref = policy.net(sample, step, cond)
            out = backend(sample, step, cond)
        assert out.shape == ref.shape
        assert float((out - ref).abs().max()) <= TOL, batch


def test_openvino_keeps_only_the_buckets_auto_gives_it(policies, cache):
    """After `auto` gave the larger batches to another engine, OpenVINO frees those buckets'
    compiled models (a copy of the weights each) and pads what it still gets to what it kept."""
    _needs("openvino")
    policy = policies[("square_ph", "edm")]
    backend = make_backend(policy.net, "openvino", horizon=16, cache_dir=cache,
                           fingerprint=policy.fingerprint, strict=True, buckets=(1, 4, 16))
    backend.keep_buckets((4,))
    assert backend.buckets == (4,) and list(backend.describe()["buckets"]) == [4]
    for batch in (1, 3, 9):
        sample, step, cond = _inputs(policy, batch)
        with torch.inference_mode():
            ref, out = policy.net(sample, step, cond), backend(sample, step, cond)
        assert float((out - ref).abs().max()) <= TOL, batch


def test_openvino_bf16_is_an_explicit_option(policies, cache):
    _needs("openvino")
    policy = policies[("square_ph", "edm")]
    backend = make_backend(policy.net, "openvino", horizon=16, cache_dir=cache,
                           fingerprint=policy.fingerprint, precision="bf16", strict=True,
                           buckets=(1, 4))
    assert backend.precision == "bf16" and backend.config["INFERENCE_PRECISION_HINT"] == "bf16"
    sample, step, cond = _inputs(policy, 4)
    with torch.inference_mode():
        ref, out = policy.net(sample, step, cond), backend(sample, step, cond)
    assert torch.isfinite(out).all()
    assert float((out - ref).abs().max()) <= 0.25 * max(1.0, float(ref.abs().max()))
    with pytest.raises(BackendError, match="not bf16"):
        make_backend(policy.net, "onnxruntime", precision="bf16", strict=True)


@pytest.mark.parametrize("preset,kernel", [("cpu", 5), ("tiny", 3)])
def test_the_matmul_form_computes_the_network(preset, kernel):
    """Every Conv1d (kernel 5 and 3, stride 1 and the stride-2 downsampling, 1x1 skips) and the
    ConvTranspose1d upsampling as matrix products: the same outputs; the original untouched."""
    from ragdp.runtime.matmul import MatMulConv1d, MatMulConvTranspose1d, matmul_form
    torch.manual_seed(0)
    net = ConditionalUnet1D(dataclasses.replace(preset_config(preset, 4, 12),
                                                kernel_size=kernel)).eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    twin = matmul_form(net)
    kinds = {type(m) for m in twin.modules()}
    assert MatMulConv1d in kinds and MatMulConvTranspose1d in kinds
    assert not any(isinstance(m, (torch.nn.Conv1d, torch.nn.ConvTranspose1d))
                   for m in twin.modules())
    for batch in (1, 5):
        x, cond, step = torch.randn(batch, 16, 4), torch.randn(batch, 12), torch.rand(batch)
        with torch.inference_mode():
            ref, out = net(x, step, cond), twin(x, step, cond)
        assert float((out - ref).abs().max()) <= 1e-5 * max(1.0, float(ref.abs().max()))
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())


@pytest.mark.parametrize("kind", ["openvino", "onnxruntime"])
def test_int8_weights_are_an_explicit_option(policies, cache, kind):
    """int8 weight-only compression (opt-in): within its build-time check of eager (0.25) and,
    measured here, within 5 % of the output's scale on the shipped policy; f32 stays exact."""
    _needs(kind)
    from ragdp.runtime.compress import weight_bytes
    policy = policies[("square_ph", "edm")]
    backend = make_backend(policy.net, kind, horizon=16, cache_dir=cache,
                           fingerprint=policy.fingerprint, precision="int8", strict=True,
                           buckets=(1, 4))
    assert backend.precision == "int8" and backend.describe()["form"] == "matmul"
    for batch in (1, 4):
        sample, step, cond = _inputs(policy, batch)
        with torch.inference_mode():
            ref, out = policy.net(sample, step, cond), backend(sample, step, cond)
        err = float((out - ref).abs().max()) / max(1.0, float(ref.abs().max()))
        assert 0 < err <= 0.05, err                # compressed: not exact, but close
    f32 = weight_bytes(policy.net, "f32")
    assert 0.25 < weight_bytes(policy.net, "int8", kind) / f32 < 0.3
    assert weight_bytes(policy.net, "bf16") / f32 == pytest.approx(0.5, abs=0.01)
    for other in ("torch", "eager"):
        with pytest.raises(BackendError, match="not int8"):
            make_backend(policy.net, other, precision="int8", strict=True)


@pytest.mark.slow
def test_the_export_is_cached_by_key_and_checked_by_hash(policies, tmp_path, caplog):
    _needs("onnxruntime")
    policy = policies[("pusht", "ddpm")]

    def build(fingerprint):
        return make_backend(policy.net, "onnxruntime", cache_dir=tmp_path,
                            fingerprint=fingerprint, strict=True)

    first = build(policy.fingerprint)
    assert not first.file.cached and first.file.path.is_file()
    again = build(policy.fingerprint)
    assert again.file.cached and again.file.path == first.file.path
    other = build("another-policy")
    assert not other.file.cached and other.file.path != first.file.path
    data = bytearray(first.file.path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    first.file.path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="ragdp.runtime"):
        rebuilt = build(policy.fingerprint)
    assert not rebuilt.file.cached and "does not match" in caplog.text
    sample, step, cond = _inputs(policy, 2)
    with torch.inference_mode():
        assert float((rebuilt(sample, step, cond) - policy.net(sample, step, cond))
                     .abs().max()) <= TOL


def test_a_missing_package_falls_back_to_eager_with_one_log_line(policies, monkeypatch, caplog):
    net = policies[("square_ph", "edm")].net
    monkeypatch.setitem(sys.modules, "openvino", None)      # import openvino -> ImportError
    with caplog.at_level(logging.WARNING, logger="ragdp.runtime"):
        backend = make_backend(net, "openvino")
    assert isinstance(backend, EagerBackend)
    assert "openvino is not installed" in backend.describe()["fallback_reason"]
    lines = [r for r in caplog.records if r.name == "ragdp.runtime"]
    assert len(lines) == 1 and "using eager" in lines[0].getMessage()
    with pytest.raises(BackendUnavailable, match="openvino is not installed"):
        make_backend(net, "openvino", strict=True)
    with pytest.raises(BackendError, match="unknown backend 'tensorrt'"):
        make_backend(net, "tensorrt")


def test_a_backend_that_fails_its_check_against_eager_is_not_used(policies, monkeypatch, caplog):
    from ragdp.runtime import eager as eager_mod
    net = policies[("square_ph", "ddpm")].net
    monkeypatch.setattr(eager_mod.TorchFilmBackend, "run", lambda self, s, f: self.trunk(s, f) + 1)
    with caplog.at_level(logging.WARNING, logger="ragdp.runtime"):
        backend = make_backend(net, "torch")
    assert isinstance(backend, EagerBackend) and "differs from eager" in caplog.text
    with pytest.raises(BackendError, match="differs from eager"):
        make_backend(net, "torch", strict=True)


@pytest.mark.slow
def test_auto_picks_per_bucket_and_stores_its_table(policies, tmp_path):
    policy = policies[("square_ph", "edm")]
    buckets = (1, 4, 16)
    auto = make_backend(policy.net, "auto", cache_dir=tmp_path, fingerprint=policy.fingerprint,
                        buckets=buckets)
    d = auto.describe()
    assert auto.kind == "auto" and sorted(auto.table) == list(buckets)
    assert set(auto.table.values()) <= set(auto.engines) <= {
        "openvino", "openvino_matmul", "onnxruntime", "torch", "eager"}
    assert not d["from_cache"] and set(d["best_ms"]) == {"1", "4", "16"}
    for kind in ("onnxruntime", "openvino", "openvino_matmul"):
        if importlib.util.find_spec(PACKAGES[kind]) is None:
            assert kind in d["skipped"]
    for batch in (1, 3, 16, 21):
        sample, step, cond = _inputs(policy, batch)
        with torch.inference_mode():
            ref, out = policy.net(sample, step, cond), auto.bind(cond)(sample, step, cond)
        assert float((out - ref).abs().max()) <= TOL, batch
    again = make_backend(policy.net, "auto", cache_dir=tmp_path, fingerprint=policy.fingerprint,
                         buckets=buckets)
    assert again.describe()["from_cache"] and again.table == auto.table


def test_other_noise_models_call_backends_like_networks():
    """The VP and VE wrappers pass (sample, step (B,) expanded, cond): a bound backend takes
    exactly that, and a different cond tensor is prepared afresh."""
    torch.manual_seed(1)
    net = ConditionalUnet1D(preset_config("tiny", input_dim=2, cond_dim=4)).eval()
    backend = make_backend(net, "torch", horizon=8, strict=True)
    cond, other = torch.randn(2, 4), torch.randn(2, 4)
    bound = backend.bind(cond)
    x = torch.randn(2, 8, 2)
    for model in (VPNoiseModel(), VENoiseModel()):
        sigma = model.schedule(5)[1].float()
        with torch.inference_mode():
            ref = model.denoiser(net, cond)(x, sigma)
            out = model.denoiser(bound, cond)(x, sigma)
            torch.testing.assert_close(out, ref, rtol=0, atol=TOL)
            torch.testing.assert_close(bound(x, torch.tensor(3.0), other),
                                       net(x, torch.tensor(3.0), other), rtol=0, atol=TOL)


@pytest.mark.slow
def test_bench_runtime_writes_its_table(tmp_path):
    """python -m bench.runtime, shortened: floor, FLOPs and a row per backend and batch."""
    out = tmp_path / "runtime.json"
    assert runtime.main(["--bundle", str(MODELS / "pusht"), "--backends", "eager", "torch",
                         "--batches", "1", "2", "--rounds", "1", "--ablations",
                         "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    f = r["forward"]
    assert f["sgemm_512_gflops"] > 0 and int(f["flops"]["2"]) == 2 * int(f["flops"]["1"]) > 0
    assert {(x["backend"], x["batch"]) for x in f["rows"]} >= {
        ("eager", 1), ("eager", 2), ("torch", 1), ("torch", 2)}
    for x in f["rows"]:
        assert x["ratio_to_floor"] == pytest.approx(x["median_ms"] / x["floor_ms"])
    assert "batch1_target_met" in f["summary"]["median"] and "1" in r["denoiser_wrapper"]


def test_cudagraph_without_a_gpu_falls_back_to_eager_and_says_why(policies):
    net = policies[("square_ph", "edm")].net            # on the CPU
    backend = make_backend(net, "cudagraph")
    assert isinstance(backend, EagerBackend)
    assert "needs the network on a CUDA device" in backend.describe()["fallback_reason"]
    with pytest.raises(BackendUnavailable, match="CUDA device"):
        make_backend(net, "cudagraph", strict=True)
    with pytest.raises(BackendError, match="runs f32/bf16/int8 only, not f16"):
        make_backend(net, "openvino", precision="f16", strict=True)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (the GPU path is "
                    "untested until a GPU session runs this)")
@pytest.mark.parametrize("precision,tol", [("f32", TOL), ("f16", 0.05)])
def test_cudagraph_equals_eager_on_a_gpu_at_every_bucket(policies, precision, tol):
    import copy
    policy = policies[("pusht", "edm")]
    net = copy.deepcopy(policy.net).cuda()
    backend = make_backend(net, "cudagraph", horizon=16, precision=precision, strict=True,
                           buckets=(1, 4, 16))
    for batch in (1, 3, 16, 37):                         # padded, exact, chunked
        sample, step, cond = (t.cuda() for t in _inputs(policy, batch))
        with torch.inference_mode():
            ref, out = net(sample, step, cond), backend(sample, step, cond)
        assert out.dtype == torch.float32 and out.shape == ref.shape
        assert float((out - ref).abs().max()) <= tol * max(1.0, float(ref.abs().max())), batch
