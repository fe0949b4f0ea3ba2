"""bench.latency over a real (tiny) bundle: every paper-grid configuration it can serve is timed
with the network evaluations the paper's step counts give; a policy it lacks is a clear error."""

import json

import pytest

from bench import latency
from ragdp.errors import ConfigError


@pytest.mark.slow
def test_paper_grid_on_a_bundle_without_a_student(tiny_bundle, tmp_path):
    out = tmp_path / "latency.json"
    assert latency.main(["--bundle", str(tiny_bundle), "--calls", "2", "--out", str(out)]) == 0
    rows = {r["name"]: r for r in json.loads(out.read_text())["configs"]}
    assert not any(n.startswith("ctm-") for n in rows)          # optional, no student here
    # floor((1 - r) T) for the RAGDP rows, the step count for the plain ones
    want = {"ddpm-100": 100, "ddpm-dpmpp-5": 5, "ddpm-ragdp-vp-0.75": 25,
            "ddpm-ragdp-vp-0.95": 5, "edm-dpmpp-40": 40, "edm-dpmpp-2": 2,
            "edm-ragdp-ve-0.875": 5, "edm-ragdp-ve-0.95": 2}
    assert {n: rows[n]["nfe"] for n in want} == want
    for r in rows.values():
        assert r["calls"] == 2 and 0 < r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]
        assert r["median_ms_per_action"] == pytest.approx(r["median_ms"] / 8)


def test_a_required_policy_the_bundle_lacks(tiny_bundle, tmp_path):
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps([{"name": "ctm-2", "policy": "ctm", "sampler": "ctm",
                                 "num_steps": 2}]))
    with pytest.raises(ConfigError, match="no policy 'square_ph-ctm' with sampler 'ctm'"):
        latency.main(["--bundle", str(tiny_bundle), "--grid", str(grid), "--calls", "1",
                      "--out", str(tmp_path / "x.json")])
