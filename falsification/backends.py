"""Where a campaign's episodes run: in this process, or on Ray actors (DESIGN.md section 9, "beyond one
machine").

A backend takes one generation's scenarios and returns, in their order, each episode's record and its
FCL confirmation. ``LocalBackend`` simulates them as one batch here. ``RayBackend`` splits them into
``workers`` contiguous chunks and gives each to a Ray actor, which builds its own controller once, from
a factory, and simulates and checks its chunk; the actors run on the cluster at ``address``, or on a
Ray instance started on this machine.

What a chunk's traces depend on besides its scenarios is the batch it ran in (its size and the row,
recorded in every ``EpisodeRecord``) and the torch thread count (``threads``). So a counterexample
found on Ray replays, with ``dmps-verify replay``, at its chunk's layout and its worker's thread
count, and the rows of a campaign resumed on another backend are read back as stored, never
recomputed. Every actor must run the same library versions as the caller; the campaign records the
caller's.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from falsification.confirm import Confirmation, confirm
from falsification.rollout import Controller, EpisodeRecord, rollout
from sim.config import SimConfig
from sim.scenario import Scenario

Evaluated = list[tuple[EpisodeRecord, Confirmation]]


class LocalBackend:
    """One batch in this process, at its torch thread count."""

    def __init__(self, controller: Controller, cfg: SimConfig, n_vehicles: int, n_robots: int):
        self.controller, self.cfg = controller, cfg
        self.n_vehicles, self.n_robots = n_vehicles, n_robots

    @property
    def threads(self) -> int:
        return torch.get_num_threads()

    def evaluate(self, scenarios: list[Scenario]) -> Evaluated:
        if not scenarios:
            return []
        recs = rollout(scenarios, self.controller, self.cfg, self.n_vehicles, self.n_robots)
        return [(r, confirm(r)) for r in recs]

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {"backend": "local", "threads": self.threads}


class _Worker:
    """The body of a Ray actor: a controller built once, then chunks simulated and checked."""

    def __init__(self, factory: Callable[[], tuple[Controller, SimConfig]], n_vehicles: int, n_robots: int, threads):
        torch.set_num_threads(threads)
        controller, cfg = factory()
        self.local = LocalBackend(controller, cfg, n_vehicles, n_robots)

    def evaluate(self, scenarios: list[Scenario]) -> Evaluated:
        return self.local.evaluate(scenarios)

    def versions(self) -> dict:
        return {"torch": torch.__version__, "torch_threads": torch.get_num_threads()}


def chunks(n: int, parts: int) -> list[range]:
    """``n`` items in at most ``parts`` contiguous, near-equal ranges (the larger first), none empty."""
    parts = max(1, min(parts, n))
    size, extra = divmod(n, parts)
    out, start = [], 0
    for k in range(parts):
        stop = start + size + (k < extra)
        out.append(range(start, stop))
        start = stop
    return out


class RayBackend:
    """Chunks of a generation on ``workers`` Ray actors, each at ``threads`` torch threads.

    Args:
        factory: builds ``(controller, SimConfig)`` inside an actor; it must pickle by reference (a
            module-level function, or a ``functools.partial`` of one).
        address: a running Ray cluster (``ray.init(address=...)``); None starts a local instance with
            ``workers * threads`` CPUs, unless Ray is already initialised in this process.
    """

    def __init__(
        self,
        factory: Callable[[], tuple[Controller, SimConfig]],
        n_vehicles: int,
        n_robots: int,
        workers: int = 2,
        threads: int = 1,
        address: str | None = None,
    ):
        if workers < 1 or threads < 1:
            raise ValueError(f"RayBackend needs workers >= 1 and threads >= 1, got {workers} and {threads}")
        try:
            import ray
        except ImportError as exc:  # an optional dependency
            raise RuntimeError("the Ray backend needs ray: pip install 'dmps-verify[ray]'") from exc
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            if address is None:
                ray.init(num_cpus=workers * threads, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
            self._started = True
        actor = ray.remote(num_cpus=threads)(_Worker)
        self.workers, self.threads, self.address = workers, threads, address
        self.actors = [actor.remote(factory, n_vehicles, n_robots, threads) for _ in range(workers)]
        worker_versions = ray.get([a.versions.remote() for a in self.actors])
        if any(v["torch"] != torch.__version__ for v in worker_versions):
            raise RuntimeError(f"Ray workers run torch {worker_versions}, this process {torch.__version__}")

    def evaluate(self, scenarios: list[Scenario]) -> Evaluated:
        if not scenarios:
            return []
        parts = chunks(len(scenarios), len(self.actors))
        futures = [a.evaluate.remote([scenarios[k] for k in part]) for a, part in zip(self.actors, parts, strict=False)]
        out: Evaluated = []
        for done in self._ray.get(futures):
            out.extend(done)
        return out

    def close(self) -> None:
        for a in self.actors:
            self._ray.kill(a)
        self.actors = []
        if self._started:
            self._ray.shutdown()

    def describe(self) -> dict:
        return {"backend": "ray", "workers": self.workers, "threads": self.threads, "address": self.address}
