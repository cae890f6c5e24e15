"""dmps-verify: checking the safety of learned multi-agent controllers at an intersection."""

__version__ = "0.1.0"
