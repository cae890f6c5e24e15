"""Profiles training iterations of a shipped recipe with pyinstrument, and times torch.tanh against other
ways to compute it, on one thread (or times one change against a baseline: ``--ab``).

The trainer is built as ``dmps-verify bench train`` builds it: the first shipped seed's settings and weights,
the budget in the middle of the chosen curriculum stage, and the scenes' starts staggered during the warm-up
(scene j restarts before warm-up iteration j mod ``--warmup``). Prints each profiled iteration's rollout and
update seconds and the share of all of them spent in the forward tanh calls, and writes the call tree to
``--out``.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/profile_train.py --variant dmps --out runs/prof_dmps.txt

With ``--ab tanh`` or ``--ab threads`` it profiles nothing and instead times ``--ab-iterations`` training
iterations after the warm-up that alternate between a baseline and one change, and prints the two medians and
the median of the paired ratios (each changed iteration over the baseline one before it; consecutive
iterations play out the same stretch of the scenes' episodes, which a whole run's median would not pair):

- ``tanh``: ``torch.tanh`` against tanh computed as ``2 sigmoid(2x) - 1``, patched into ``torch.tanh`` and
  ``nn.Tanh`` for this process only, so every tanh of the rollout and the update takes it. It measures what
  that would save a real iteration before any model code is changed.
- ``threads``: one torch thread against two (``torch.set_num_threads``), for a run alone on the 2 cores.

The baseline is put back before the script ends.
"""

from __future__ import annotations

import argparse
import re
import statistics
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


def _tanh_via_sigmoid(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    if out is not None:
        return torch.sigmoid(2.0 * x, out=out).mul_(2.0).sub_(1.0)
    return 2.0 * torch.sigmoid(2.0 * x) - 1.0


_ORIGINAL = {"tanh": torch.tanh, "Tanh.forward": torch.nn.Tanh.forward}


def _use_tanh_via_sigmoid(on: bool) -> None:
    """Patches the sigmoid form into ``torch.tanh`` and ``nn.Tanh`` (on) or puts the originals back (off)."""
    torch.tanh = _tanh_via_sigmoid if on else _ORIGINAL["tanh"]
    torch.nn.Tanh.forward = (lambda self, x: _tanh_via_sigmoid(x)) if on else _ORIGINAL["Tanh.forward"]


def _use_two_threads(on: bool) -> None:
    torch.set_num_threads(2 if on else 1)


AB_SWITCHES = {
    "tanh": ("torch.tanh", "2 sigmoid(2x) - 1", _use_tanh_via_sigmoid),
    "threads": ("one thread", "two threads", _use_two_threads),
}
"""``--ab`` choices: (name of the baseline, name of the alternative, the switch between them)."""


def ab_iterations(tr, what: str, iterations: int) -> tuple[list[float], list[float]]:
    """Seconds of ``iterations`` training iterations that alternate between the baseline (even ones) and the
    alternative (odd ones) of ``AB_SWITCHES[what]``; the baseline is restored afterwards."""
    base_name, alt_name, switch = AB_SWITCHES[what]
    times: tuple[list[float], list[float]] = ([], [])
    try:
        for i in range(iterations):
            alt = i % 2 == 1
            switch(alt)
            t0 = time.perf_counter()
            tr.update(tr.rollout())
            times[alt].append(time.perf_counter() - t0)
            print(f"iteration {i}: {alt_name if alt else base_name} {times[alt][-1]:.2f} s", flush=True)
    finally:
        switch(False)
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default="dmps")
    p.add_argument("--stage", type=int, default=1, help="curriculum stage index (0 light, 1 dense)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--out", type=Path, help="where the call tree goes (required unless --ab)")
    p.add_argument("--ab", choices=sorted(AB_SWITCHES), help="time alternating iterations instead of profiling")
    p.add_argument("--ab-iterations", type=int, default=16, metavar="N", help="iterations of --ab, both kinds")
    a = p.parse_args()
    if a.ab is None and a.out is None:
        p.error("--out is required unless --ab is given")
    if a.ab and a.ab_iterations < 2:
        p.error("--ab-iterations needs at least 2, one of each kind")

    from dmps_verify.bench import cpu_model, place_in_stage, shipped_trainer, staggered_warmup
    from dmps_verify.policies import MODELS_DIR

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        tr, stages, _ = shipped_trainer(a.variant, MODELS_DIR, tmp)
        place_in_stage(tr, stages, a.stage)
        staggered_warmup(tr, a.warmup)
        if a.ab:
            base, alt = ab_iterations(tr, a.ab, a.ab_iterations)
            base_name, alt_name, _ = AB_SWITCHES[a.ab]
            ratios = [y / x for x, y in zip(base, alt, strict=False)]  # an odd N leaves one unpaired
            print(
                f"{a.variant}, stage {tr.density_now()}, {cpu_model()}: median iteration "
                f"{statistics.median(base):.2f} s with {base_name}, {statistics.median(alt):.2f} s with {alt_name} "
                f"(ratio {statistics.median(alt) / statistics.median(base):.3f}); median paired ratio "
                f"{statistics.median(ratios):.3f} over {len(ratios)} pairs"
            )
            return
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
