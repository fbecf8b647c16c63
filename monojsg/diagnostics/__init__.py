"""Diagnostics: instruments that measure what limits a trained model (``monojsg diagnose …``).

The refinement's ceiling, the perfect-cue probe, the depth report, the NOC-quality curve and the
controlled test-time inputs (lidar NOC, noise, dropout, GT boxes). Nothing in the product imports
this package; see ``docs/architecture.md``.
"""
