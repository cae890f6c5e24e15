"""Checkpoints as safetensors + JSON, with an integrity check. No pickle anywhere.

``<dir>/<name>.safetensors`` holds flat tensors; ``<dir>/<name>.json`` holds the config, the
non-tensor state, and the SHA-256 of the tensor file. Loading verifies the hash first, so a
truncated or altered file gives a clear ``CheckpointError`` instead of garbage weights.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, truncated, tampered with or of the wrong kind."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def flatten(prefix: str, obj, tensors: dict, meta: dict) -> None:
    """Splits a nested dict/list of tensors and plain values into flat tensors and JSON."""
    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().cpu().contiguous()
    elif isinstance(obj, dict):
        meta[prefix] = {"__dict__": [str(k) for k in obj]}
        for k, v in obj.items():
            flatten(f"{prefix}/{k}", v, tensors, meta)
    elif isinstance(obj, (list, tuple)):
        meta[prefix] = {"__list__": len(obj)}
        for i, v in enumerate(obj):
            flatten(f"{prefix}/{i}", v, tensors, meta)
    else:
        meta[prefix] = {"__value__": obj}


def unflatten(prefix: str, tensors: dict, meta: dict):
    if prefix in tensors:
        return tensors[prefix]
    node = meta[prefix]
    if "__dict__" in node:
        return {_key(k): unflatten(f"{prefix}/{k}", tensors, meta) for k in node["__dict__"]}
    if "__list__" in node:
        return [unflatten(f"{prefix}/{i}", tensors, meta) for i in range(node["__list__"])]
    return node["__value__"]


def _key(k: str):
    return int(k) if k.isdigit() else k


def save(directory: str | Path, name: str, state: dict, info: dict) -> Path:
    """Writes ``state`` (nested tensors and plain values) and ``info`` (JSON) atomically."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors: dict = {}
    meta: dict = {}
    flatten("state", state, tensors, meta)
    st_path = directory / f"{name}.safetensors"
    tmp = st_path.with_suffix(".safetensors.tmp")
    save_file(tensors, str(tmp))
    digest = _sha256(tmp)
    os.replace(tmp, st_path)
    doc = {"format": "dmps-verify/checkpoint", "version": 1, "sha256": digest, "info": info, "structure": meta}
    js_path = directory / f"{name}.json"
    js_tmp = js_path.with_suffix(".json.tmp")
    js_tmp.write_text(json.dumps(doc, indent=1))
    os.replace(js_tmp, js_path)
    return st_path


def load(directory: str | Path, name: str) -> tuple[dict, dict]:
    """Reads a checkpoint; returns (state, info). Raises CheckpointError on any defect."""
    state, info, _ = load_verified(directory, name)
    return state, info


def load_verified(directory: str | Path, name: str) -> tuple[dict, dict, str]:
    """``load``, with the SHA-256 of the safetensors file as it was checked: (state, info, sha256)."""
    directory = Path(directory)
    st_path, js_path = directory / f"{name}.safetensors", directory / f"{name}.json"
    if not st_path.exists() or not js_path.exists():
        raise CheckpointError(f"no checkpoint {name!r} in {directory} (need {st_path.name} and {js_path.name})")
    try:
        doc = json.loads(js_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{js_path}: not valid JSON ({exc.msg})") from None
    if doc.get("format") != "dmps-verify/checkpoint":
        raise CheckpointError(f"{js_path}: not a dmps-verify checkpoint")
    digest = _sha256(st_path)
    if digest != doc.get("sha256"):
        raise CheckpointError(f"{st_path}: SHA-256 mismatch (file truncated or altered); refusing to load")
    try:
        tensors = load_file(str(st_path))
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{st_path}: unreadable safetensors file ({exc})") from None
    try:
        state = unflatten("state", tensors, doc["structure"])
    except KeyError as exc:
        raise CheckpointError(f"{js_path}: structure does not match the tensors (missing {exc})") from None
    return state, doc["info"], digest
