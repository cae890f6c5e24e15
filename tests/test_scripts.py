"""The scripts that choose and copy the iterates to ship (scripts/take_iterate.py, scripts/failed_runs.py)."""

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
