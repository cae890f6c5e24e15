import os

import torch
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", derandomize=True, deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
# Two threads on the 2-core CI machine; OMP_NUM_THREADS, where set, wins (one thread beside a training run:
# two OpenMP threads on a core that a training holds make every small op wait on the other).
torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS") or 2))
