"""`bench_dmps` times the paper's preset and the shipped checkpoint's own size, horizon included."""

from dmps_verify.bench import bench_dmps, shipped_dmps_size
from dmps_verify.policies import default_policy


def test_bench_dmps_reports_the_shipped_checkpoints_size_and_horizon():
    cfg = default_policy().agents.dmps.cfg
    assert shipped_dmps_size() == (cfg.latent_dim, cfg.hidden_dim, cfg.horizon)
    res = bench_dmps(repeats=3, batch=2, batched_calls=4)
    shipped = res["shipped"]
    assert (shipped["latent_dim"], shipped["hidden_dim"], shipped["horizon"]) == shipped_dmps_size()
    assert (res["latent_256"]["latent_dim"], res["latent_256"]["horizon"]) == (256, 10)
    for key in ("latent_256", "shipped", "shipped_forward", "latent_256_autograd", "shipped_autograd"):
        assert res[key]["method"] == (key.split("_")[-1] if key.endswith(("_forward", "_autograd")) else "adjoint")
        assert 0 < res[key]["p50_ms"] <= res[key]["p99_ms"] and res[key]["batched_agent_steps_per_s"] > 0
        assert res[key]["batched_calls"] == 4
    assert bench_dmps((32, 32, 3), repeats=2, batch=2)["shipped"]["horizon"] == 3
