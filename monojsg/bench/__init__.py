"""Benchmarks: one module per measured stage, each behind a ``monojsg bench …`` command.

Nothing in the product imports this package; see ``docs/architecture.md``.
"""
