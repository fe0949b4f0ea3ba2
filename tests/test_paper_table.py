"""bench.paper_table over sweep folders: recovery = success / the base's, incomplete runs left
out."""

import json

from bench import paper_table
from envs.episode import wilson_interval


def _summary(path, successes, episodes=50, complete=True):
    rate = successes / episodes
    path.write_text(json.dumps({"success_rate": rate, "successes": successes, "episodes": episodes,
                                "ci95": list(wilson_interval(successes, episodes)),
                                "complete": complete, "latency_per_action_ms": 1.0}))


def test_recovery_and_incomplete_configs(tmp_path, capsys):
    a, b = tmp_path / "task_a", tmp_path / "task_b"
    for d in (a, b):
        d.mkdir()
        (d / "grid.json").write_text("[]")
    _summary(a / "edm-dpmpp-40.json", 40)
    _summary(a / "edm-ragdp-ve-0.95.json", 30)
    _summary(a / "edm-dpmpp-2.json", 10, episodes=20, complete=False)   # interrupted
    _summary(b / "edm-dpmpp-40.json", 25)
    _summary(b / "edm-ragdp-ve-0.95.json", 25)
    out = tmp_path / "table.json"
    paper_table.main([str(a), str(b), "--out", str(out)])
    captured = capsys.readouterr()
    table = json.loads(out.read_text())
    ve = table["tasks"]["task_a"]["RAGDP-VE (EDM-40)"]["x20"]
    assert abs(ve["recovery"] - 30 / 40) < 1e-12 and ve["episodes"] == 50
    assert table["tasks"]["task_b"]["RAGDP-VE (EDM-40)"]["x20"]["recovery"] == 1.0
    assert "x20" not in table["tasks"]["task_a"]["DPM++ (EDM-40)"]      # the incomplete run
    assert "edm-dpmpp-2.json: not complete (20 episodes)" in captured.err
    ve_row = next(line for line in captured.out.splitlines() if line.startswith("| RAGDP-VE"))
    assert "| 88% |" in ve_row          # mean recovery over the two tasks: (75 % + 100 %) / 2


def test_a_base_without_success_leaves_its_task_out_of_the_mean_and_says_so(tmp_path, capsys):
    a, b = tmp_path / "task_a", tmp_path / "task_b"
    for d in (a, b):
        d.mkdir()
    _summary(a / "ddpm-100.json", 20)
    _summary(a / "ddpm-dpmpp-5.json", 10)
    _summary(b / "ddpm-100.json", 0)
    _summary(b / "ddpm-dpmpp-5.json", 3)
    out = tmp_path / "table.json"
    paper_table.main([str(a), str(b), "--out", str(out)])
    table = json.loads(out.read_text())
    assert table["tasks"]["task_b"]["DPM++ (DDPM-100)"]["x20"]["recovery"] is None
    assert table["mean"]["DPM++ (DDPM-100)"]["x20"] == {"recovery": 0.5, "tasks": 1, "of": 2}
    assert table["mean"]["DPM++ (DDPM-100)"]["x10"]["recovery"] is None       # not run
    row = next(line for line in capsys.readouterr().out.splitlines()
               if line.startswith("| DPM++ (DDPM-100)"))
    assert "| 50% (1 of 2 tasks) |" in row
