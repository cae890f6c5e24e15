"""`bench train` times a shipped recipe's training iterations per curriculum density and projects its budget."""

import json

import pytest

from dmps_verify.bench import bench_train, projected_minutes, stage_rates_from_history
from dmps_verify.cli import main


def test_rates_from_a_runs_log_skip_the_first_row_of_each_density():
    rows = [
        {"agent_steps": 100, "wall_s": 50.0, "density": "light"},  # includes compilation: no rate from it
        {"agent_steps": 200, "wall_s": 51.0, "density": "light"},
        {"agent_steps": 300, "wall_s": 53.0, "density": "light"},
        {"agent_steps": 400, "wall_s": 60.0, "density": "dense"},  # the switch: left out
        {"agent_steps": 500, "wall_s": 64.0, "density": "dense"},
    ]
    assert stage_rates_from_history(rows) == {"light": pytest.approx(75.0), "dense": pytest.approx(25.0)}


def test_the_projection_sums_each_stage_at_its_own_rate():
    stages = [("light", 0.25), ("dense", 1.0)]
    # 250 agent-steps at 5/s and 750 at 2.5/s: 50 s + 300 s.
    assert projected_minutes(stages, 1000, {"light": 5.0, "dense": 2.5}) == pytest.approx(350 / 60)
    with pytest.raises(KeyError):
        projected_minutes(stages, 1000, {"dense": 2.5})


def test_bench_train_times_each_density_of_a_shipped_recipe(tmp_path):
    models = tmp_path / "models"
    tiny = ["--steps", "4800", "--num-envs", "4", "--rollout-len", "12", "--set", "curriculum=light:0.5"]
    assert main(["train", "--variant", "dmps", "--seed", "0", "--out", str(models / "dmps" / "seed0"), *tiny]) == 0
    res = bench_train(["dmps"], iterations=2, warmup=2, models_root=models)  # warm-up 2: scenes 1 and 3 restart
    rec = res["dmps"]
    assert rec["stages"] == [["light", 0.5], ["dense", 1.0]] and rec["num_envs"] == 4
    per_iter = 4 * 12 * 25  # scenes x steps x slots
    for density in ("light", "dense"):
        assert rec["agent_steps_per_s"][density] == pytest.approx(per_iter / rec["iteration_s"][density])
    expected = (2400 / rec["agent_steps_per_s"]["light"] + 2400 / rec["agent_steps_per_s"]["dense"]) / 60
    assert rec["projected_min"] == pytest.approx(expected)
    assert set(rec["as_trained_agent_steps_per_s"]) <= {"light", "dense"}
    assert res["settings"]["iterations"] == 2 and "logical CPUs" in res["settings"]["machine"]
    json.dumps(res)  # --json prints it
    with pytest.raises(FileNotFoundError):
        bench_train(["am"], models_root=models)


def test_bench_train_refuses_an_unknown_variant(capsys):
    assert main(["bench", "train", "--variants", "dmps,nope"]) == 2
    assert "nope" in capsys.readouterr().err
