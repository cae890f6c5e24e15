"""Recordings saved to disk, so that a compared state is the same state on every machine.

A counterexample file stores spawn timings and the digest of the trace FCL confirmed. Replaying it
(``compare.record_counterexample``) reproduces that trace bit for bit only on a CPU that rounds the policy's
matrix products as the campaign's did: on another (an Intel Xeon with AVX-512 against the AMD EPYC that ran
the shipped campaigns) the trace drifts, and the state at a given step is no longer the confirmed one. A saved
recording holds the trace itself: the poses and status codes of every step and, for the steps asked for, the
scene, observation and nominal action, as a checkpoint (safetensors + JSON with the tensor file's SHA-256,
``dmps_verify.checkpoint``). The comparison of agent i at step t needs step t's and the poses after it.

Loading checks the file's hash, that the policy config it is loaded against is the one it was recorded under,
and that its poses and status codes still give the trace digest it was saved with.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from controllers.scene import Scene
from dmps_verify import checkpoint
from dmps_verify.compare import Recording

_SCENE_ARRAYS = [f.name for f in dataclasses.fields(Scene) if f.name != "cfg"]


class RecordingError(ValueError):
    """A saved recording that is missing, altered, or of another config than the policy's."""


class _Steps:
    """A recording's per-step list, holding only the saved steps; any other gives a clear IndexError."""

    def __init__(self, items: dict[int, object], length: int):
        self._items, self._length = items, length

    def __len__(self) -> int:
        return self._length

    def __getitem__(self, t: int):
        if t < 0:
            t += self._length
        if t not in self._items:
            saved = sorted(self._items)
            raise IndexError(f"step {t} is not in this saved recording (saved steps {saved[0]}-{saved[-1]})")
        return self._items[t]


def _config_json(cfg) -> str:
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True, default=str)


def save_recording(
    rec: Recording, directory: str | Path, name: str, steps: range | None = None, info: dict | None = None
) -> Path:
    """Writes ``rec`` as ``<directory>/<name>.safetensors`` and ``.json``, with the scenes, observations and
    nominal actions of ``steps`` (all by default); ``info`` (JSON) is kept beside it, with the trace digest, the
    config and the steps. Returns the tensor file's path."""
    steps = range(len(rec.scenes)) if steps is None else steps
    if len(steps) == 0 or steps.step != 1 or steps.start < 0 or steps.stop > len(rec.scenes):
        raise ValueError(f"steps: need a non-empty run of steps within 0..{len(rec.scenes)}, got {steps}")
    kept = [rec.scenes[t] for t in steps]
    scenes = {k: torch.from_numpy(np.stack([getattr(s, k) for s in kept])) for k in _SCENE_ARRAYS}
    state = {
        "scenes": scenes,  # (S, N, ...) each, S saved steps
        "obs": torch.stack([rec.obs[t] for t in steps]),  # (S, N, O)
        "nominal": torch.stack([rec.nominal[t] for t in steps]),  # (S, N, 2)
        "poses": torch.from_numpy(np.ascontiguousarray(rec.poses)),
        "on_map": torch.from_numpy(np.ascontiguousarray(rec.on_map)),
        "status": torch.from_numpy(np.ascontiguousarray(rec.status)),
        "low": rec.low,
        "high": rec.high,
    }
    doc = {
        **(info or {}),
        "kind": "dmps-verify/recording",
        "trace_sha256": rec.trace_sha256(),
        "config": _config_json(rec.cfg),
        "steps": [steps.start, steps.stop],
    }
    return checkpoint.save(directory, name, state, doc)


def load_recording(directory: str | Path, name: str, cfg) -> tuple[Recording, dict]:
    """Reads a recording saved by ``save_recording`` under the policy config ``cfg``; returns it and its info.

    Raises RecordingError where the files are missing or altered, where ``cfg`` is not the config it was
    recorded under, or where its trace no longer gives the digest it was saved with."""
    try:
        state, info = checkpoint.load(directory, name)
    except checkpoint.CheckpointError as exc:
        raise RecordingError(str(exc)) from None
    if info.get("kind") != "dmps-verify/recording":
        raise RecordingError(f"{Path(directory) / name}: a checkpoint, not a saved recording")
    if info["config"] != _config_json(cfg):
        raise RecordingError(f"{Path(directory) / name}: recorded under another config than the policy's")
    arrays = {k: v.numpy() for k, v in state["scenes"].items()}
    first, stop = info["steps"]
    length = len(state["poses"])

    def per_step(items) -> _Steps:
        return _Steps(dict(zip(range(first, stop), items, strict=True)), length)

    scenes = [Scene(**{k: a[k_t] for k, a in arrays.items()}, cfg=cfg) for k_t in range(stop - first)]
    rec = Recording(
        per_step(scenes),
        per_step(state["obs"].unbind(0)),
        per_step(state["nominal"].unbind(0)),
        state["poses"].numpy(),
        state["on_map"].numpy(),
        state["low"],
        state["high"],
        cfg,
        state["status"].numpy(),
    )
    if rec.trace_sha256() != info["trace_sha256"]:
        raise RecordingError(f"{Path(directory) / name}: its trace does not give the digest it was saved with")
    return rec, info
