"""Falsification: adversarial search over scenario parameters (DESIGN.md section 9)."""
