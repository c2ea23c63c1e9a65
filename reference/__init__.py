"""Reference oracle of SPEC.md (loop-based, float64, CPU): what the tests check every path against."""

from .oracle import PRESETS, coverage_radius, fps, select

__all__ = ["PRESETS", "coverage_radius", "fps", "select"]
