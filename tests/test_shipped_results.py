"""The shipped Table I and II are what this code gives for the shipped checkpoints.

Each shipped seed's evaluation is cached beside its checkpoint, keyed by the checkpoint's sha256 and
by ``evaluate.code_fingerprint()`` (the modules the evaluated policies and the simulator import). This
test fails when a change to that code, or to a checkpoint, has not been followed by evaluating the
shipped seeds again (`dmps-verify evaluate --scenario dense --episodes 200`, docs/RESULTS.md gives
the two-process commands), and when the committed tables differ from what the caches tabulate to.
"""

import json

import dmps_verify.evaluate as ev
from controllers.variants import VARIANTS
from dmps_verify.policies import MODELS_DIR, shipped_seeds

RESULTS = ev.ROOT / "docs" / "results"


def test_every_shipped_cache_is_current():
    code = ev.code_fingerprint()
    stale = []
    for variant in VARIANTS:
        seeds = shipped_seeds(variant, MODELS_DIR)
        assert len(seeds) >= 3, variant
        for folder in seeds:
            cache = folder / "eval_dense_200.json"
            assert cache.exists(), f"{cache} missing"
            key = json.loads(cache.read_text())["key"]
            sha = json.loads((folder / "final.json").read_text())["sha256"]
            if key["code_sha256"] != code or key["checkpoint_sha256"] != sha:
                stale.append(f"{variant}/{folder.name}")
    assert not stale, f"cached evaluations made by other code or weights: {stale}"


def test_committed_tables_are_the_caches_tabulated(tmp_path, monkeypatch):
    def no_rollouts(*a, **k):
        raise AssertionError("a shipped seed's cached evaluation is stale")

    monkeypatch.setattr(ev, "run_episodes", no_rollouts)
    results = ev.evaluate(list(VARIANTS), 200, "dense")
    ev.write_tables(results, tmp_path)
    for name in ("table1.json", "table2.json", "claims.json", "table1.md", "table2.md"):
        assert (tmp_path / name).read_text() == (RESULTS / name).read_text(), name


def test_delay_store_is_current():
    """The per-agent outcomes behind docs/results/delay/ (scripts/delay_breakdown.py) are keyed the same way."""
    code = ev.code_fingerprint()
    store = RESULTS / "delay"
    stale = []
    for variant in ("am", "dmps", "vanilla", "rs"):
        for folder in shipped_seeds(variant, MODELS_DIR):
            key = json.loads((store / f"{variant}_{folder.name}.json").read_text())
            sha = json.loads((folder / "final.json").read_text())["sha256"]
            if key["code_sha256"] != code or key["checkpoint_sha256"] != sha:
                stale.append(f"{variant}/{folder.name}")
    assert not stale, f"delay store made by other code or weights: {stale}"
