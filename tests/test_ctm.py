"""The consistency-trajectory (CTM) student: its parametrisation against closed forms, the
distillation against the teacher's ODE, and a distilled tiny student served over HTTP."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from test_service_support import running, windows

from ragdp.distill import CTMObjective, heun_step
from ragdp.noise import CTMConfig, CTMNoiseModel, VEConfig, VENoiseModel
from ragdp.sampling import SamplingError, make_plan
from ragdp.solvers import heun
from ragdp.unet import ConditionalUnet1D, preset_config

ROOT = Path(__file__).resolve().parents[1]


def nets(seed: int = 0):
    torch.manual_seed(seed)
    cfg = preset_config("tiny", input_dim=3, cond_dim=5)
    teacher = ConditionalUnet1D(cfg).eval()
    student = ConditionalUnet1D(dataclasses.replace(cfg, target_step=True))
    student.load_state_dict(teacher.state_dict(), strict=False)
    return teacher, student


def test_schedule_every_jump_moves():
    m = CTMNoiseModel()
    assert m.schedule(1).tolist() == [80.0, 0.0]
    for n in (2, 3, 4):
        s = m.schedule(n)
        assert len(s) == n + 1 and s[0] == 80.0 and s[-1] == 0.0
        assert (s[1:] < s[:-1]).all()
        # the interior points are those of the (n + 1)-point Karras schedule
        torch.testing.assert_close(s[1:-1], VENoiseModel().schedule(n + 1)[1:-2])


def test_untrained_student_is_one_euler_step_of_its_teacher():
    """G(x, t, s) = (s/t) x + (1 - s/t) D(x, t) when the target-step input is still zero."""
    teacher, student = nets()
    edm, ctm = VENoiseModel(), CTMNoiseModel()
    cond = torch.randn(4, 5)
    x = torch.randn(4, 16, 3) * 10
    D = edm.denoiser(teacher, cond)
    G = ctm.denoiser(student, cond)
    with torch.no_grad():
        for t, s in [(80.0, 0.0), (10.0, 2.5), (0.5, 0.1)]:
            t_, s_ = torch.tensor(t, dtype=torch.float64), torch.tensor(s, dtype=torch.float64)
            euler = x + (x - D(x, t_)) / t * (s - t)
            torch.testing.assert_close(G.jump(x, t_, s_), euler, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(G(x, torch.tensor(3.0)), D(x, torch.tensor(3.0)))


def test_heun_step_matches_the_heun_solver_row_by_row():
    teacher, _ = nets()
    edm = VENoiseModel()
    cond = torch.randn(3, 5)
    x = torch.randn(3, 16, 3) * 5
    t = torch.tensor([5.0, 1.0, 0.3]).view(3, 1, 1)
    u = torch.tensor([3.0, 0.5, 0.0]).view(3, 1, 1)
    with torch.no_grad():
        got = heun_step(edm.denoiser(teacher, cond), x, t, u, 0.002)
        for r in range(3):
            D = edm.denoiser(teacher, cond[r:r + 1])
            want = heun(D, x[r:r + 1], torch.tensor([t[r, 0, 0], u[r, 0, 0]])).x
            torch.testing.assert_close(got[r:r + 1], want, rtol=1e-5, atol=1e-5)


def test_plans_validate_the_ctm_sampler():
    ctm = CTMNoiseModel(CTMConfig())
    plan = make_plan(ctm, sampler="ctm", num_steps=2)
    assert plan.expected_nfe == 2 and plan.start == "prior"
    with pytest.raises(SamplingError, match="not valid for a CTM model"):
        make_plan(ctm, sampler="dpmpp", num_steps=10)
    with pytest.raises(SamplingError, match="not valid for a VE model"):
        make_plan(VENoiseModel(VEConfig()), sampler="ctm", num_steps=2)
    with pytest.raises(SamplingError, match="num_steps"):
        make_plan(ctm, sampler="ctm", num_steps=41)
    # the advertised maximum works (it once asked the schedule for 41 points and failed)
    top = make_plan(ctm, sampler="ctm", num_steps=ctm.max_steps)
    assert top.expected_nfe == ctm.max_steps and len(top.sigmas) == ctm.max_steps + 1
    assert (top.sigmas[:-1] > top.sigmas[1:]).all() and top.sigmas[-1] == 0


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)    # tiny matrices: more threads only add contention
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_distillation_brings_one_jump_towards_the_teachers_ode(one_thread):
    """Teacher: a tiny EDM net trained for nothing -- still a fixed ODE. After distillation the
    student's single jump from sigma_max lands closer to the teacher's 40-step Heun solution
    than the untrained student's (which is one Euler step)."""
    teacher, student = nets(1)
    target = ConditionalUnet1D(student.cfg).eval().requires_grad_(False)
    teacher.requires_grad_(False)
    edm, ctm = VENoiseModel(), CTMNoiseModel()
    obj = CTMObjective(ctm, edm, teacher, target, bins=10, dsm_weight=0.0)
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(256, 5, generator=g)
    x0 = torch.randn(256, 16, 3, generator=g) * 0.5
    z = torch.randn(64, 16, 3, generator=g) * 80.0

    def gap() -> float:
        with torch.no_grad():
            ode = heun(edm.denoiser(teacher, cond[:64]), z, edm.schedule(40)).x
            one = ctm.denoiser(student, cond[:64]).jump(z, torch.tensor(80.0), torch.tensor(0.0))
            return float(((one - ode) ** 2).mean())

    before = gap()
    opt = torch.optim.Adam(student.parameters(), lr=2e-3)
    for _ in range(80):
        target.load_state_dict(student.state_dict())
        idx = torch.randint(256, (64,), generator=g)
        loss = obj(student, x0[idx], cond[idx], g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = gap()
    assert after < 0.5 * before, (before, after)


def test_train_cli_refuses_ctm_without_a_teacher(square_demos, tmp_path):
    r = subprocess.run([sys.executable, "-m", "ragdp.train", "--data", str(square_demos),
                        "--model", "ctm", "--out", str(tmp_path / "x"), "--steps", "2"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "--teacher is required" in r.stderr


@pytest.fixture(scope="module")
def ctm_bundle(tiny_bundle, square_demos, tmp_path_factory):
    """A tiny student distilled for a few steps from the tiny bundle's EDM policy, merged
    beside its teacher."""
    from ragdp.bundle import merge_bundles
    root = tmp_path_factory.mktemp("ctm")
    subprocess.run([sys.executable, "-m", "ragdp.train", "--data", str(square_demos),
                    "--model", "ctm", "--teacher", str(tiny_bundle), "--teacher-policy", "edm",
                    "--out", str(root / "run"), "--steps", "8", "--batch-size", "16",
                    "--lr", "1e-4", "--warmup", "2", "--ckpt-every", "8", "--threads", "1",
                    "--no-progress"], check=True, cwd=ROOT, timeout=600)
    return merge_bundles(root / "square_ph", [tiny_bundle, root / "run" / "bundle"])


@pytest.mark.slow
def test_distilled_student_serves_with_one_to_four_jumps(ctm_bundle, square_demos):
    window = windows(square_demos, 1)[0]
    obs = {k: v.tolist() for k, v in window.items()}
    with running(ctm_bundle) as srv, httpx.Client(base_url=srv.http_url, timeout=30) as c:
        listing = {p["name"]: p for p in c.get("/v1/policies").json()["policies"]}
        assert listing["square_ph-ctm"]["samplers"] == ["ctm"]
        assert listing["square_ph-ctm"]["model"] == "ctm"
        outs = []
        for n in (1, 2, 4):
            r = c.post("/act", json={"policy": "square_ph-ctm", "sampler": "ctm",
                                     "num_steps": n, "seed": 3, "observation": obs})
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["nfe"] == n and np.isfinite(body["actions"]).all()
            outs.append(np.array(body["actions"]))
        assert not np.allclose(outs[0], outs[2])
        # the advertised maximum answers (it was a non-JSON 500, and gRPC UNKNOWN)
        top = listing["square_ph-ctm"]["max_steps"]
        r = c.post("/act", json={"policy": "square_ph-ctm", "num_steps": top, "seed": 3,
                                 "observation": obs})
        assert r.status_code == 200 and r.json()["nfe"] == top, r.text
        bad = c.post("/act", json={"policy": "square_ph-ctm", "sampler": "ragdp-ve",
                                   "leap_ratio": 0.5, "observation": obs})
        assert bad.status_code == 422 and "ctm" in bad.text.lower()
