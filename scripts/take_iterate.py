"""Copies one iterate of a training run (a snapshot or ``final``) into a folder as that folder's ``final``
checkpoint, the layout ``dmps-verify evaluate --models`` and ``scripts/ship_models.sh`` read. The copy is
byte for byte (the checkpoint's sha256 still matches); the JSON gains a top-level ``taken_from`` record
(run folder, iterate, agent-steps, and the selection file that chose it, if given).

    .venv/bin/python scripts/take_iterate.py RUN_DIR NAME DEST [--selection SEL.json]
"""

import argparse
import json
import shutil
from pathlib import Path

from dmps_verify import checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("name")
    parser.add_argument("dest", type=Path)
    parser.add_argument("--selection", type=Path, default=None)
    opt = parser.parse_args()
    try:
        checkpoint.load(opt.run, opt.name)  # refuses a missing, truncated or tampered iterate
    except checkpoint.CheckpointError as exc:
        raise SystemExit(f"take_iterate: {exc}") from None
    opt.dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(opt.run / f"{opt.name}.safetensors", opt.dest / "final.safetensors")
    doc = json.loads((opt.run / f"{opt.name}.json").read_text())
    doc["taken_from"] = {
        "run": str(opt.run),
        "iterate": opt.name,
        "agent_steps": doc["info"]["agent_steps"],
        "selection": str(opt.selection) if opt.selection else None,
    }
    (opt.dest / "final.json").write_text(json.dumps(doc, indent=1))
    if (opt.run / "config.json").exists():
        shutil.copyfile(opt.run / "config.json", opt.dest / "config.json")
    checkpoint.load(opt.dest, "final")
    print(f"{opt.run}/{opt.name} ({doc['info']['agent_steps']:,} agent-steps) -> {opt.dest}/final")


if __name__ == "__main__":
    main()
