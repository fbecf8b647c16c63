"""Shared test fixtures.

Real samples live in ``../shared/data`` beside the checkout (8 KITTI frames, Waymo v1/v2 samples);
tests that use them skip when that folder is absent. The package never reads it at run time.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real sample data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def kitti_sample_root(shared_data: Path) -> Path:
    root = shared_data / "kitti"
    if not (root / "training").is_dir():
        pytest.skip(f"KITTI samples not found at {root}")
    return root


@pytest.fixture(scope="session")
def waymo_sample_root(shared_data: Path) -> Path:
    root = shared_data / "waymo"
    if not root.is_dir():
        pytest.skip(f"Waymo samples not found at {root}")
    return root


@pytest.fixture(scope="session")
def s3_server():
    """A real S3-compatible HTTP server (moto in server mode) on 127.0.0.1 for the whole session.

    Yields a :class:`monojsg.testing.LocalS3Server`; use :func:`s3_env` to point pyarrow at it.
    """
    pytest.importorskip("moto", reason="moto[server] is in the dev extra")
    from monojsg.testing.s3_server import LocalS3Server

    with LocalS3Server() as server:
        yield server


@pytest.fixture
def s3_env(s3_server, monkeypatch):
    """The endpoint and dummy credentials of :func:`s3_server` in the environment; a fresh bucket.

    Returns ``(server, bucket_uri)``.
    """
    import uuid

    for k, v in s3_server.env().items():
        monkeypatch.setenv(k, v)
    bucket = s3_server.create_bucket(f"t-{uuid.uuid4().hex[:12]}")
    return s3_server, bucket
