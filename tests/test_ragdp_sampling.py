"""RAGDP start points (Algorithms 1 and 2) and request validation."""

import pytest
import torch
from gmm import edm_net, standard_mixture, vp_epsilon_net

from ragdp.noise import VEConfig, VENoiseModel, VPConfig, VPNoiseModel
from ragdp.sampling import RowNoise, SamplingError, make_plan, run_plan

GMM = standard_mixture()
VP = VPNoiseModel(VPConfig())
VE = VENoiseModel(VEConfig())
NETS = {"vp": vp_epsilon_net(GMM, VP), "ve": edm_net(GMM, VE)}
SEEDS = list(range(10, 26))


def run(model, sampler, retrieved=None, seeds=SEEDS, **kw):
    plan = make_plan(model, sampler=sampler, **kw)
    den = model.denoiser(NETS[model.kind], torch.zeros(len(seeds), 1))
    out = run_plan(plan, model, den, RowNoise(seeds, GMM.shape, dtype=torch.float64), retrieved)
    assert out.nfe == plan.expected_nfe
    return out


def chunks(value, n=len(SEEDS)):
    return torch.as_tensor(value, dtype=torch.float64).expand(n, *GMM.shape).clone()


@pytest.mark.parametrize("model,base,steps", [(VP, "ddpm", 100), (VP, "ddim", 10),
                                              (VP, "dpmpp", 10), (VE, "dpmpp", 40),
                                              (VE, "heun", 10)])
def test_ragdp_vp_at_r0_equals_the_plain_sampler(model, base, steps):
    retrieved = chunks([0.3, -0.2])
    plain = run(model, base, num_steps=steps)
    rag = run(model, "ragdp-vp", retrieved, num_steps=steps, leap_ratio=0.0, base=base)
    assert rag.nfe == plain.nfe
    assert torch.equal(rag.x, plain.x)


@pytest.mark.parametrize("model,base,steps", [(VP, "ddpm", 100), (VE, "dpmpp", 40)])
def test_ragdp_vp_as_r_goes_to_1_returns_the_retrieved_chunk(model, base, steps):
    retrieved = chunks(GMM.mu[1]) + 0.05  # near, not on, a mode
    # floor((1 - r) T) = 0: no denoising at all, the retrieved chunk is executed as is
    out = run(model, "ragdp-vp", retrieved, num_steps=steps, leap_ratio=0.999, base=base)
    assert out.nfe == 0 and torch.equal(out.x, retrieved)
    # and the output moves continuously towards it as r grows
    dist = [float((run(model, "ragdp-vp", retrieved, num_steps=steps, leap_ratio=r,
                       base=base).x - retrieved).norm(dim=-1).mean())
            for r in (0.5, 0.8, 0.95)]
    assert dist[0] > dist[1] > dist[2], dist


def test_ragdp_vp_steers_to_the_retrieved_mode_and_counts_steps():
    # r = 0.85 starts at sigma_15 ~ 0.25, about half the distance between modes: retrieval
    # picks the mode (at r = 0.75, sigma_25 ~ 0.43, a few rows already cross over)
    for j in range(3):
        out = run(VP, "ragdp-vp", chunks(GMM.mu[j]), num_steps=100, leap_ratio=0.85)
        assert out.nfe == 15
        assert (GMM.assign(out.x) == j).all()
    # the plain sampler visits several modes for the same seeds
    assert len(set(GMM.assign(run(VP, "ddpm", num_steps=100).x).tolist())) > 1


def test_ragdp_ve_with_zero_chunk_and_all_steps_equals_plain_ve_sampler():
    for base in ("dpmpp", "euler", "heun"):
        plain = run(VE, base, num_steps=40)
        rag = run(VE, "ragdp-ve", chunks(0.0), num_steps=40, leap_ratio=0.0, base=base)
        assert torch.equal(rag.x, plain.x), base


def test_ragdp_ve_on_a_ddpm_model_is_its_sampler_on_coarse_steps():
    """On a DDPM model sigma_max (the last timestep's, ~2000) drowns the chunk: a zero chunk at
    r = 0 is the plain sampler (its prior is N(0, 1 + sigma_max^2) in these coordinates)."""
    for base in ("ddim", "dpmpp"):
        plain = run(VP, base, num_steps=20)
        rag = run(VP, "ragdp-ve", chunks(0.0), num_steps=20, leap_ratio=0.0, base=base)
        torch.testing.assert_close(rag.x, plain.x, rtol=0, atol=1e-5)
    plan = make_plan(VP, sampler="ragdp-ve", num_steps=100, leap_ratio=0.9)
    assert plan.expected_nfe == 10 and plan.base == "ddpm"
    assert torch.equal(plan.sigmas, VP.schedule(100)[::10])


@pytest.mark.parametrize("r,nfe", [(0.75, 10), (0.875, 5), (0.95, 2), (0.99, 0)])
def test_ragdp_ve_takes_coarse_steps_over_the_full_range(r, nfe):
    plan = make_plan(VE, sampler="ragdp-ve", num_steps=40, leap_ratio=r)
    assert plan.expected_nfe == nfe
    if nfe:
        assert float(plan.sigmas[0]) == pytest.approx(80.0)   # always from sigma_max
        assert float(plan.sigmas[-2]) >= 0.002 and float(plan.sigmas[-1]) == 0.0
        full = VE.schedule(40)
        stride = 40 // nfe
        assert torch.equal(plan.sigmas, full[::stride])     # Algorithm 2's stride T / n
    out = run(VE, "ragdp-ve", chunks(GMM.mu[2]), num_steps=40, leap_ratio=r)
    assert out.nfe == nfe


def test_heun_base_counts_two_evaluations_per_step_but_the_last():
    plan = make_plan(VE, sampler="ragdp-ve", num_steps=40, leap_ratio=0.75, base="heun")
    assert plan.expected_nfe == 19


@pytest.mark.parametrize("model,kw,match", [
    (VP, dict(sampler="heun"), "not valid for a VP model"),
    (VP, dict(sampler="ragdp-auto"), "unknown sampler 'ragdp-auto'"),
    (VE, dict(sampler="ddpm"), "not valid for a VE model"),
    (VP, dict(sampler="nope"), "unknown sampler 'nope'"),
    (VP, dict(sampler="ddpm", num_steps=101), r"num_steps must be in \[1, 100\]"),
    (VP, dict(sampler="ddpm", num_steps=0), r"num_steps must be in \[1, 100\]"),
    (VE, dict(sampler="ragdp-ve", leap_ratio=1.0), r"leap_ratio must be in \[0, 1\)"),
    (VE, dict(sampler="ragdp-ve", leap_ratio=-0.1), r"leap_ratio must be in \[0, 1\)"),
    (VE, dict(sampler="ragdp-ve", leap_ratio=float("nan")), r"leap_ratio must be in \[0, 1\)"),
    (VE, dict(sampler="dpmpp", leap_ratio=0.5), "applies to ragdp samplers only"),
    (VE, dict(sampler="ragdp-vp", base="ddpm"), "base sampler 'ddpm' is not valid"),
])
def test_invalid_requests_say_what_is_wrong(model, kw, match):
    with pytest.raises(SamplingError, match=match):
        make_plan(model, **kw)


def test_retrieval_samplers_need_a_chunk():
    with pytest.raises(SamplingError, match="needs a retrieved chunk"):
        run(VE, "ragdp-ve", None, leap_ratio=0.5)


def test_defaults_bounds_and_the_start_are_each_decided_in_one_function():
    """The sampling pipeline's single points of decision (issue 31): default filling only in
    fill_defaults, a sampling field's bounds only in bound_problem (check_bounds narrows them
    per model), the start only in choose_start; the noise schedules check nothing."""
    import ast
    import pathlib
    root = pathlib.Path(__file__).resolve().parents[1]
    calls: dict[str, set[str]] = {"fill_defaults": set(), "bound_problem": set(),
                                  "choose_start": set(), "guess": set(), "retrieve": set(),
                                  "_start_without_knowledge_base": set()}
    for path in [*root.glob("ragdp/**/*.py"), *root.glob("service/**/*.py"),
                 root / "ragdp_wire/contract.py"]:
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.Call):
                    name = getattr(node.func, "id", getattr(node.func, "attr", None))
                    if name in calls:
                        calls[name].add(f"{path.relative_to(root)}:{fn.name}")
    assert calls["fill_defaults"] == {"ragdp/sampling.py:resolve"}
    assert calls["bound_problem"] == {"ragdp_wire/contract.py:check",
                                      "ragdp/sampling.py:check_bounds",
                                      "service/requests.py:prepare"}   # executed_steps only
    prepare = (root / "service/requests.py").read_text()
    assert prepare.count("bound_problem(") == 1 and "bound_problem(EXECUTED_STEPS" in prepare
    assert calls["choose_start"] == {"ragdp/policy.py:act"}
    # a warm row continues its previous chunk only in choose_start (and its own helper for a
    # policy without a knowledge base, called from there alone)
    assert calls["guess"] == {"ragdp/sampling.py:choose_start",
                              "ragdp/sampling.py:_start_without_knowledge_base"}
    assert calls["_start_without_knowledge_base"] == {"ragdp/sampling.py:choose_start"}
    # the knowledge base is searched for a start only there (the admin and CLI tools search
    # it to report, not to start)
    assert {c for c in calls["retrieve"] if c.startswith(("ragdp/policy", "ragdp/sampling"))} \
        == {"ragdp/sampling.py:choose_start"}
    noise = (root / "ragdp/noise.py").read_text()
    assert "num_steps must be" not in noise and "start_sigma must be" not in noise
