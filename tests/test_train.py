"""Training through the real CLI on tiny budgets: every variant saves, resumes and loads."""

import json

import pytest
import torch

from controllers.variants import VARIANTS
from dmps_verify import checkpoint
from dmps_verify.cli import main
from dmps_verify.train import TrainArgs, Trainer

TINY = ["--steps", "4800", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_train_save_resume_load(variant, tmp_path):
    out = tmp_path / variant
    assert main(["train", "--variant", variant, "--seed", "1", "--out", str(out), *TINY]) == 0
    info = json.loads((out / "final.json").read_text())["info"]
    assert info["iteration"] == 4 and info["agent_steps"] == 4800  # 4 x 4 scenarios x 12 steps x 25 slots
    # Resume with a larger budget: continues from iteration 4 rather than starting over.
    more = ["--steps", "7200", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]
    assert main(["train", "--variant", variant, "--seed", "1", "--out", str(out), "--resume", *more]) == 0
    info2 = json.loads((out / "final.json").read_text())["info"]
    assert info2["iteration"] == 6 and len(info2["history"]) == 6
    # Load into a fresh trainer: weights identical to the saved ones.
    tr = Trainer(TrainArgs(**info2["args"]))
    tr.restore("final")
    state, _ = checkpoint.load(out, "final")
    for name, tensor in tr.agents.state_dict().items():
        assert torch.equal(tensor, state["agents"][name])
    if variant.startswith("dmps"):
        assert "dmps/critic" in info2["history"][-1]


def test_truncated_or_tampered_checkpoint_is_refused(tmp_path):
    state = {"w": torch.arange(6.0).reshape(2, 3), "nested": {"k": [1, 2], "t": torch.ones(2)}}
    checkpoint.save(tmp_path, "c", state, {"note": "x"})
    back, info = checkpoint.load(tmp_path, "c")
    assert torch.equal(back["w"], state["w"]) and back["nested"]["k"] == [1, 2] and info == {"note": "x"}
    path = tmp_path / "c.safetensors"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(checkpoint.CheckpointError, match="SHA-256"):
        checkpoint.load(tmp_path, "c")
    flipped = bytearray(data)
    flipped[-1] ^= 0xFF
    path.write_bytes(bytes(flipped))
    with pytest.raises(checkpoint.CheckpointError, match="SHA-256"):
        checkpoint.load(tmp_path, "c")
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.load(tmp_path, "missing")


def test_bad_variant_exits_2(tmp_path):
    assert main(["train", "--variant", "bogus", "--out", str(tmp_path)]) == 2
