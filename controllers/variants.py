"""The training variants of DESIGN.md section 6 and what each changes."""

from __future__ import annotations

from dataclasses import dataclass, replace

from sim.config import RewardConfig, SimConfig

VARIANTS = ("vanilla", "rs", "am", "dmps", "dmps-no-pred", "dmps-no-grad")


@dataclass(frozen=True)
class VariantSpec:
    name: str
    uses_dmps_model: bool = False
    """A latent model and critic are trained alongside the policy."""
    correction: str = "none"
    """``none``, ``gradient`` (the DMPS step) or ``fixed`` (a heuristic brake when C is high)."""
    horizon: int = 10
    """DMPS horizon H (1 for the w/o-prediction ablation)."""
    discrete: bool = False
    """AM-MAPPO: a discrete action set masked by constant-velocity prediction."""
    reward: RewardConfig = RewardConfig()


def variant_spec(name: str) -> VariantSpec:
    if name == "vanilla":
        return VariantSpec(name)
    if name == "rs":
        # Reward shaping: a five times heavier dense proximity penalty.
        return VariantSpec(name, reward=replace(RewardConfig(), proximity=1.0))
    if name == "am":
        return VariantSpec(name, discrete=True)
    if name == "dmps":
        return VariantSpec(name, uses_dmps_model=True, correction="gradient")
    if name == "dmps-no-pred":
        return VariantSpec(name, uses_dmps_model=True, correction="gradient", horizon=1)
    if name == "dmps-no-grad":
        return VariantSpec(name, uses_dmps_model=True, correction="fixed")
    raise ValueError(f"unknown variant {name!r} (known: {', '.join(VARIANTS)})")


def sim_config_for(spec: VariantSpec, base: SimConfig | None = None) -> SimConfig:
    return replace(base or SimConfig(), reward=spec.reward)
