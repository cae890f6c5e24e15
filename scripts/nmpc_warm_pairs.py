"""The warm H = 10 NMPC solves of `dmps-verify bench safety` alone (its states, agents and loop, the first 12 steps),
for comparing two trees: run it with PYTHONPATH set to each checkout in turn. The swept bound is off where the tree
has one, so both trees solve the same NLPs. Prints the per-repeat median solve time, IPOPT iterations and the
problem-building time as JSON, with a digest of the states.

The agent choice and the warm loop repeat those of ``dmps_verify.bench.bench_safety`` on purpose: the script has to run
under older trees too (705e1c1 in docs/BENCHMARKS.md), so it uses only the API both have, not a helper factored out
of today's bench."""

import hashlib
import json
import time

import numpy as np
import torch

from controllers.nmpc import NMPCConfig, problem_for, solve_start
from controllers.scene import scene_from_state
from dmps_verify import bench


def bench_agents(scenes: list, n_scenes: int, per_class: int = 4) -> list[tuple[float, int, int, bool]]:
    """``(nearest distance, scene, agent, is vehicle)`` of the bench's NMPC agents: the ``per_class`` vehicles and
    robots of the first state's ``n_scenes`` scenes (``(scene, nominal)`` pairs) with the nearest neighbour."""
    cands = []
    for b, (scene, _) in enumerate(scenes[:n_scenes]):
        for i in np.nonzero(scene.active)[0]:
            d = np.hypot(*(scene.pos_m[scene.active] - scene.pos_m[i]).T)
            d = np.sort(d)[1] if d.size > 1 else np.inf
            cands.append((d, b, int(i), bool(scene.is_vehicle[i])))
    cands.sort()
    return [c for c in cands if c[3]][:per_class] + [c for c in cands if not c[3]][:per_class]


def main() -> None:
    torch.set_num_threads(1)
    _, _, cfg = bench._dmps_model()
    states = list(bench._safety_states(2, 60, 12, cfg=cfg))
    scenes = []
    digest = hashlib.sha256()  # the states, so two trees can be seen to time the same ones
    for env, _, nom in states:
        for b in range(2):
            scene = scene_from_state(env.batch, env.state, b, env.cfg)
            scenes.append((scene, nom[b].double().numpy()))
            digest.update(np.round(scene.pos_m[scene.active], 6).tobytes())
            digest.update(np.round(scenes[-1][1], 6).tobytes())
    chosen = bench_agents(scenes, 2)
    kw = {"swept_bound": False} if "swept_bound" in NMPCConfig.__dataclass_fields__ else {}
    ncfg = NMPCConfig(horizon=10, **kw)
    out = {}
    for rep in range(3):
        warm, iters, build = [], [], []
        for _, b, i, _v in chosen:
            prev = None
            for k in range(len(states)):
                scene, nom = scenes[k * 2 + b]
                if not scene.active[i]:
                    break
                t0 = time.perf_counter()
                p = problem_for(scene, i, nom[i], ncfg)
                build.append(time.perf_counter() - t0)
                if prev is not None and prev[0].feasible:
                    rec, o = solve_start(p, p.nominal, ncfg, "warm", warm_from=prev[1])
                    warm.append(rec.solve_ms)
                    iters.append(rec.iterations)
                else:
                    rec, o = solve_start(p, p.nominal, ncfg, "nominal")
                prev = (rec, o)
        out[rep] = {
            "warm_p50_ms": float(np.median(warm)),
            "n": len(warm),
            "iters": float(np.median(iters)),
            "iters_sum": int(np.sum(iters)),
            "problem_p50_ms": 1e3 * float(np.median(build)),
        }
    print(json.dumps({"bound_off": bool(kw), "states_sha256": digest.hexdigest()[:16], **out}))


if __name__ == "__main__":
    main()
