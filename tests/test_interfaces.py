"""The PettingZoo wrapper and the CLI, through their real entry points."""

import json
import subprocess
import sys

from pettingzoo.test import parallel_api_test

from dmps_verify.cli import main
from sim.pettingzoo_env import IntersectionParallelEnv


def test_parallel_api():
    parallel_api_test(IntersectionParallelEnv(density="light"), num_cycles=600)


def test_simulate_cli_writes_metrics(tmp_path, capsys):
    rc = main(
        [
            "simulate",
            "--scenario",
            "light",
            "--episodes",
            "3",
            "--controller",
            "scripted",
            "--out",
            str(tmp_path),
            "--render",
            "png",
        ]
    )
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("collision_rate", "vr_collision_rate", "success_rate", "avg_delay_s", "energy_kwh_per_100km"):
        assert key in m
    assert m["success_rate"]["of"] == 3 * 7
    assert (tmp_path / "episode0.png").stat().st_size > 10_000
    assert "success_rate" in capsys.readouterr().out


def test_scenario_cli_and_bad_file_exit_2(tmp_path):
    path = tmp_path / "dense.json"
    assert main(["scenario", "--density", "dense", "--seed", "4", "--out", str(path)]) == 0
    data = json.loads(path.read_text())
    data["agents"][2]["lane"] = 9
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    out = tmp_path / "never"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dmps_verify.cli",
            "simulate",
            "--scenario",
            str(bad),
            "--episodes",
            "1",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "agents[2].lane" in lines[0]
    assert not out.exists()


def test_layout_cli(tmp_path):
    assert main(["layout", "--out", str(tmp_path / "layout.png")]) == 0
    assert (tmp_path / "layout.png").stat().st_size > 10_000
