"""Fixtures for the tests and the benches: fake batches, known-geometry shards, the local S3 server.

Nothing in the product imports this package; see ``docs/architecture.md``.
"""
