"""Profiles training iterations of a shipped recipe with pyinstrument, and times torch.tanh against other
ways to compute it, on one thread.

The trainer is built as ``dmps-verify bench train`` builds it: the first shipped seed's settings and weights,
the budget in the middle of the chosen curriculum stage, and the scenes' starts staggered during the warm-up
(scene j restarts before warm-up iteration j mod ``--warmup``). Prints each profiled iteration's rollout and
update seconds and the share of all of them spent in the forward tanh calls, and writes the call tree to
``--out``.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/profile_train.py --variant dmps --out runs/prof_dmps.txt
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

import torch


def tanh_timings(rows: int = 1600, width: int = 128, repeats: int = 2000) -> list[tuple[str, float, float]]:
    """(name, ns per element, largest absolute difference from torch.tanh on [-10, 10]) for each method."""

    def via_sigmoid(x: torch.Tensor) -> torch.Tensor:  # tanh(x) = 2 sigmoid(2x) - 1
        return torch.sigmoid(2.0 * x).mul_(2.0).sub_(1.0)

    methods = {
        "torch.tanh": torch.tanh,
        "2 sigmoid(2x) - 1": via_sigmoid,
        "torch.compile(torch.tanh)": torch.compile(torch.tanh, dynamic=False),
    }
    x = torch.randn(rows, width, generator=torch.Generator().manual_seed(0)) * 2.0
    grid = torch.linspace(-10.0, 10.0, 100_001)
    out = []
    for name, fn in methods.items():
        for _ in range(50):
            fn(x)
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn(x)
        per = (time.perf_counter() - t0) / repeats
        err = float((fn(grid) - torch.tanh(grid)).abs().max())
        out.append((name, per / x.numel() * 1e9, err))
    return out


def profiled_iterations(tr, iterations: int) -> tuple[str, float]:
    """Runs ``iterations`` training iterations under pyinstrument; returns the call tree and its seconds."""
    from pyinstrument import Profiler

    prof = Profiler(interval=0.002)
    prof.start()
    for _ in range(iterations):
        t0 = time.perf_counter()
        r = tr.rollout()
        t1 = time.perf_counter()
        tr.update(r)
        print(f"rollout {t1 - t0:.2f} s, update {time.perf_counter() - t1:.2f} s", flush=True)
    prof.stop()
    return prof.output_text(unicode=False, color=False, show_all=True), prof.last_session.duration


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default="dmps")
    p.add_argument("--stage", type=int, default=1, help="curriculum stage index (0 light, 1 dense)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()

    from dmps_verify.bench import cpu_model, place_in_stage, shipped_trainer, staggered_warmup
    from dmps_verify.policies import MODELS_DIR

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        tr, stages, _ = shipped_trainer(a.variant, MODELS_DIR, tmp)
        place_in_stage(tr, stages, a.stage)
        staggered_warmup(tr, a.warmup)
        text, total = profiled_iterations(tr, a.iterations)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    tanh = sum(float(m.group(1)) for m in re.finditer(r"(\d+\.\d+) _VariableFunctionsClass\.tanh ", text))
    print(
        f"{a.variant}, stage {tr.density_now()}, {cpu_model()}: {total:.1f} s profiled, forward tanh {tanh:.2f} s "
        f"({100 * tanh / total:.1f}%); call tree in {a.out}"
    )
    for name, ns, err in tanh_timings():
        print(f"  {name:28s} {ns:5.2f} ns/element, max |difference from torch.tanh| {err:.1e}")


if __name__ == "__main__":
    main()
