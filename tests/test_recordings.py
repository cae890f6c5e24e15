"""Saved recordings (dmps_verify.recordings): the same states, step for step, and clear errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from dmps_verify import compare as cmp
from dmps_verify.policies import default_policy
from dmps_verify.recordings import RecordingError, load_recording, save_recording
from sim.scenario import generate


def untimed(x):
    """``x`` without its wall-clock fields (``*_ms``), which differ between two runs of the same solve."""
    if isinstance(x, dict):
        return {k: untimed(v) for k, v in x.items() if not k.endswith("_ms")}
    if isinstance(x, list):
        return [untimed(v) for v in x]
    return x


@pytest.fixture(scope="module")
def recorded():
    pol = default_policy()
    return pol, cmp.record_episode(generate("light", 3), pol)


def test_a_saved_recording_loads_to_the_same_trace_states_and_comparison(recorded, tmp_path):
    pol, rec = recorded
    save_recording(rec, tmp_path, "ep", range(38, 43), {"note": "kept"})
    back, info = load_recording(tmp_path, "ep", pol.cfg)
    assert info["note"] == "kept" and info["steps"] == [38, 43]
    assert back.trace_sha256() == rec.trace_sha256() and len(back.scenes) == len(rec.scenes)
    assert np.array_equal(back.poses, rec.poses) and np.array_equal(back.on_map, rec.on_map)
    assert np.array_equal(back.status, rec.status)
    assert torch.equal(back.low, rec.low) and torch.equal(back.high, rec.high)
    for t in range(38, 43):
        assert torch.equal(back.obs[t], rec.obs[t]) and torch.equal(back.nominal[t], rec.nominal[t])
        for f in dataclasses.fields(rec.scenes[t]):
            a, b = getattr(back.scenes[t], f.name), getattr(rec.scenes[t], f.name)
            assert (a == b) if f.name == "cfg" else (a.dtype == b.dtype and np.array_equal(a, b)), f.name
    t = 40
    i = int(np.nonzero(rec.scenes[t].active)[0][0])
    same = untimed(cmp.compare_state(back, pol, t, i, alpha_grid=4))
    assert same == untimed(cmp.compare_state(rec, pol, t, i, alpha_grid=4))
    with pytest.raises(IndexError, match="step 37 is not in this saved recording"):
        back.scenes[37]


def test_an_altered_or_foreign_recording_is_refused(recorded, tmp_path):
    pol, rec = recorded
    save_recording(rec, tmp_path, "ep", range(0, 2))
    other = dataclasses.replace(pol.cfg, dt_s=pol.cfg.dt_s * 2)
    with pytest.raises(RecordingError, match="another config"):
        load_recording(tmp_path, "ep", other)
    doc = json.loads((tmp_path / "ep.json").read_text())
    doc["info"]["trace_sha256"] = "0" * 64
    (tmp_path / "ep.json").write_text(json.dumps(doc))
    with pytest.raises(RecordingError, match="digest it was saved with"):
        load_recording(tmp_path, "ep", pol.cfg)
    with open(tmp_path / "ep.safetensors", "r+b") as f:
        f.seek(-1, 2)
        f.write(b"\x01")
    with pytest.raises(RecordingError, match="SHA-256 mismatch"):
        load_recording(tmp_path, "ep", pol.cfg)
    with pytest.raises(RecordingError, match="no checkpoint"):
        load_recording(tmp_path, "missing", pol.cfg)
    with pytest.raises(ValueError, match="steps"):
        save_recording(rec, tmp_path, "bad", range(5, 5))
