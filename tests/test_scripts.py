"""The scripts that choose, copy and time the iterates to ship (take_iterate.py, failed_runs.py, matrix_times.py)."""

import json
import subprocess
import sys
from pathlib import Path

from dmps_verify.cli import main
from dmps_verify.policies import load_policy

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--steps", "4800", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]


def script(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / name), *args], capture_output=True, text=True)


def test_take_iterate_copies_a_snapshot_byte_for_byte_and_refuses_a_tampered_one(tmp_path):
    run, dest = tmp_path / "run", tmp_path / "ship" / "vanilla" / "seed0"
    snaps = ["--set", "snapshot_every=2", "--set", "snapshot_from=0.0"]
    assert main(["train", "--variant", "vanilla", "--out", str(run), *TINY, *snaps]) == 0
    assert (run / "snap2400.safetensors").exists()
    done = script("take_iterate.py", str(run), "snap2400", str(dest), "--selection", "sel.json")
    assert done.returncode == 0, done.stderr
    assert (dest / "final.safetensors").read_bytes() == (run / "snap2400.safetensors").read_bytes()
    doc = json.loads((dest / "final.json").read_text())
    assert doc["taken_from"] == {"run": str(run), "iterate": "snap2400", "agent_steps": 2400, "selection": "sel.json"}
    assert doc["info"]["agent_steps"] == 2400
    load_policy(dest)  # loads as a shipped checkpoint
    blob = bytearray((run / "snap4800.safetensors").read_bytes())
    blob[-1] ^= 0xFF
    (run / "snap4800.safetensors").write_bytes(bytes(blob))
    bad = script("take_iterate.py", str(run), "snap4800", str(tmp_path / "other"))
    assert bad.returncode != 0 and "SHA-256 mismatch" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "other" / "final.safetensors").exists()


def test_failed_runs_flags_a_class_under_the_floor_over_the_last_iterations(tmp_path):
    def write(name, rows):
        folder = tmp_path / name
        folder.mkdir()
        doc = {"info": {"history": rows, "agent_steps": 10, "args": {"steps": 10}}}
        (folder / "final.json").write_text(json.dumps(doc))
        return str(folder)

    early_freeze = [{"v/success_rate": 0.0, "r/success_rate": 70.0}] * 5 + [
        {"v/success_rate": 60.0, "r/success_rate": 70.0}
    ] * 20
    late_freeze = [{"v/success_rate": 60.0, "r/success_rate": 70.0}] * 20 + [
        {"v/success_rate": 60.0, "r/success_rate": 2.0}
    ] * 20
    out = script("failed_runs.py", write("a", early_freeze), write("b", late_freeze)).stdout.splitlines()
    assert out[0].endswith("ok; last 20 iterations: vehicles 60.0%, robots 70.0%")  # recovered in time
    assert "FAILED (robots under 10%)" in out[1]


def test_matrix_times_counts_only_evaluated_seeds_and_flags_those_over_the_budget(tmp_path):
    stage = tmp_path / "stage"
    (stage / "log").mkdir(parents=True)

    def seed(variant, k, wall_s, evaluated=True):
        f = stage / variant / f"seed{k}"
        f.mkdir(parents=True)
        (f / "final.json").write_text(json.dumps({"info": {"wall_s": wall_s}}))
        if evaluated:
            (f / "eval_dense_200.json").write_text("{}")

    seed("dmps", 10, 46.5 * 60)  # numeric order puts seed 10 after seed 2
    seed("dmps", 2, 20.0 * 60)
    seed("am", 0, 44.9 * 60)
    seed("am", 1, 50.0 * 60, evaluated=False)  # trained but not evaluated: not counted
    (stage / "log" / "imported_times.tsv").write_text("step\tvariant\tseed\tseconds\ntrain\tdmps\t2\t1500\n")
    (stage / "log" / "times.tsv").write_text("train\tdmps\t10\t3000\nselect\tdmps\t10\t400\n")
    done = script("matrix_times.py", "--stage", str(stage))
    assert done.returncode == 0, done.stderr
    rows = {line.split(" | ")[0].strip("| "): line for line in done.stdout.splitlines() if line.startswith("| ")}
    assert rows["dmps"] == "| dmps | seed 2 20.0 (25.0), seed 10 46.5 (50.0) | 46.5 | 10 |"
    assert rows["am"] == "| am | seed 0 44.9 (-) | 44.9 | none |"
    assert rows["vanilla"] == "| vanilla | none staged | - | - |"
    assert "3 seeds staged; minutes to the chosen iterate 20.0-46.5; 1 over 45." in done.stdout
    assert script("matrix_times.py", "--stage", str(tmp_path / "nothing")).returncode == 2
