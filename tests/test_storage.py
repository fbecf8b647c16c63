"""monojsg.storage: local paths and s3:// URIs against a real S3-compatible server (moto, 127.0.0.1)."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from monojsg import storage


def test_local_roundtrip_atomic(tmp_path):
    target = tmp_path / "a" / "b.json"
    storage.write_text(target, "{}")
    assert target.read_text() == "{}"
    assert not (tmp_path / "a" / "b.json.tmp").exists()
    assert storage.stat(target).size == 2
    assert storage.exists(tmp_path / "a") and not storage.exists(tmp_path / "nope")
    assert storage.list_files(tmp_path / "a") == [str(target)]
    with pytest.raises(storage.StorageError, match="not found") as e:
        storage.read_bytes(tmp_path / "missing.txt")
    assert e.value.errno == 2
    storage.delete(target)
    assert storage.stat(target) is None


def test_join_and_options():
    assert storage.join("s3://b/x/", "y", "z.txt") == "s3://b/x/y/z.txt"
    assert storage.join("/tmp/x", "y") == "/tmp/x/y"
    assert storage.parse_storage_options('{"a": 1}') == {"a": 1}
    assert storage.parse_storage_options("endpoint_url=http://h:1,region=r") == {"endpoint_url": "http://h:1", "region": "r"}
    with pytest.raises(ValueError, match="key=value"):
        storage.parse_storage_options("nonsense")
    assert storage.is_local("rel/path") and storage.is_local("file:///x") and not storage.is_local("s3://b/k")


def test_s3_roundtrip(s3_env, tmp_path):
    server, bucket = s3_env
    uri = storage.join(bucket, "dir", "file.bin")
    storage.write_bytes(uri, b"hello")
    assert storage.read_bytes(uri) == b"hello"
    st = storage.stat(uri)
    assert st is not None and st.size == 5
    assert storage.list_files(storage.join(bucket, "dir")) == [uri]
    assert storage.exists(storage.join(bucket, "dir"))
    with pytest.raises(storage.StorageError, match="not found"):
        storage.read_bytes(storage.join(bucket, "dir", "missing"))
    # Parquet through open_input / open_output
    import pyarrow as pa

    table = pa.table({"x": list(range(10))})
    with storage.open_output(storage.join(bucket, "t.parquet")) as f:
        pq.write_table(table, f)
    with storage.open_input(storage.join(bucket, "t.parquet")) as f:
        assert pq.read_table(f).equals(table)
    storage.delete(uri)
    assert storage.stat(uri) is None


def test_s3_explicit_storage_options(s3_server):
    bucket = s3_server.create_bucket("explicit-opts")
    opts = s3_server.storage_options()
    uri = storage.join(bucket, "k.txt")
    storage.write_text(uri, "v", storage_options=opts)
    assert storage.read_text(uri, storage_options=opts) == "v"


def test_default_options_reach_child_processes(s3_server, monkeypatch):
    """--storage-options become the process default and reach a spawned worker through the environment."""
    import multiprocessing as mp

    for k in ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.delenv(storage.OPTIONS_ENV, raising=False)
    bucket = s3_server.create_bucket("default-opts")
    uri = storage.join(bucket, "child.txt")
    storage.set_default_options(s3_server.storage_options())
    try:
        with mp.get_context("spawn").Pool(1) as pool:
            pool.apply(storage.write_text, (uri, "from a child"))
        assert storage.read_text(uri) == "from a child"
    finally:
        storage.set_default_options(None)
