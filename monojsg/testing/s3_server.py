"""A local S3-compatible HTTP server for tests and benchmarks: moto in server mode on 127.0.0.1.

Runs moto's server application in a subprocess (its own interpreter, so a busy test process does
not slow it down) on a free loopback port and tears it down on exit::

    with LocalS3Server() as s3:
        s3.create_bucket("shards")
        env = s3.env()            # AWS_ENDPOINT_URL, dummy credentials, region
        ...                       # monojsg commands read and write s3://shards/...

``LocalS3Server(latency_ms=20)`` answers every request ``latency_ms`` later (a WSGI middleware
around moto's application; requests are served by concurrent threads, so the delays overlap as
an object store's round trips do): a cold bucket far away, on loopback.

moto is a test-only dependency (the ``dev`` extra); nothing else in monojsg imports this module.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

#: Dummy credentials moto accepts (any value works; these are the ones its docs use).
TEST_CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}

#: Client settings for the test server only. Current AWS SDKs (the one inside pyarrow included) add a
#: CRC checksum to every upload by default (``aws-chunked`` bodies with a trailing checksum), which
#: moto decodes and verifies in Python: that about doubles its CPU per uploaded byte (the "S3 server
#: CPU s" column of ``monojsg bench preprocess --local-s3``), CPU it takes from the job it serves on
#: a small machine.
#: ``WHEN_REQUIRED`` is the SDKs' documented switch back to checksums only where an API requires
#: them. Real buckets keep the SDK defaults: nothing in monojsg sets this outside this test server.
TEST_CLIENT_SETTINGS = {"AWS_REQUEST_CHECKSUM_CALCULATION": "WHEN_REQUIRED", "AWS_RESPONSE_CHECKSUM_VALIDATION": "WHEN_REQUIRED"}


def serve_s3(host: str, port: int, latency_ms: float = 0.0) -> None:
    """Serve moto's S3-compatible application on ``host:port`` (threaded), every response
    ``latency_ms`` late. What :class:`LocalS3Server` runs in its subprocess (``python -m moto.server``
    plus the delay). Werkzeug's server closes the connection after each response, so every request
    also pays a new connection (and a server thread): a pessimistic object store."""
    import signal

    from moto.moto_server.werkzeug_app import DomainDispatcherApplication, MotoRequestHandler, create_backend_app
    from werkzeug.serving import run_simple

    os.environ.setdefault("MOTO_PORT", str(port))
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    app = DomainDispatcherApplication(create_backend_app)
    delay = max(0.0, float(latency_ms)) / 1000.0

    def delayed(environ: dict[str, Any], start_response: Any) -> Any:
        if delay:
            time.sleep(delay)
        return app(environ, start_response)

    run_simple(host, int(port), delayed, threaded=True, request_handler=MotoRequestHandler)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LocalS3Server:
    """moto's S3 server on ``127.0.0.1:<port>`` in a subprocess; ``latency_ms`` added to every request."""

    def __init__(self, port: int | None = None, startup_timeout_s: float = 30.0, latency_ms: float = 0.0) -> None:
        try:
            import moto  # noqa: F401
        except ImportError:
            raise RuntimeError("the local S3 server needs moto[server] (pip install 'monojsg[dev]')") from None
        self.port = port or _free_port()
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self.startup_timeout_s = startup_timeout_s
        self.latency_ms = float(latency_ms)
        self._proc: subprocess.Popen[bytes] | None = None

    def start(self) -> LocalS3Server:
        env = {**os.environ, **TEST_CREDENTIALS}
        code = f"from monojsg.testing.s3_server import serve_s3; serve_s3('127.0.0.1', {self.port}, {self.latency_ms!r})"
        self._proc = subprocess.Popen(
            [sys.executable, "-c", code],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise RuntimeError(f"moto server exited with code {self._proc.returncode} on port {self.port}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return self
            except OSError:
                time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"moto server did not start on port {self.port} within {self.startup_timeout_s} s")

    def stop(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._proc = None

    def cpu_seconds(self) -> float:
        """CPU time (user + system) the server process has used so far (Linux ``/proc``; 0.0 elsewhere).

        Benchmarks read it around a run: on a small machine the server competes with the job for
        the same cores, and its share says how much of an object-store slowdown is the test server's.
        """
        if self._proc is None:
            return 0.0
        try:
            with open(f"/proc/{self._proc.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def env(self) -> dict[str, str]:
        """Environment variables that point pyarrow (and monojsg subprocesses) at this server."""
        return {**TEST_CREDENTIALS, **TEST_CLIENT_SETTINGS, "AWS_ENDPOINT_URL": self.endpoint}

    def storage_options(self) -> dict[str, Any]:
        """The same as explicit ``storage_options`` (``--storage-options`` JSON)."""
        return {
            "endpoint_override": self.endpoint,
            "access_key": TEST_CREDENTIALS["AWS_ACCESS_KEY_ID"],
            "secret_key": TEST_CREDENTIALS["AWS_SECRET_ACCESS_KEY"],
            "region": TEST_CREDENTIALS["AWS_DEFAULT_REGION"],
        }

    def create_bucket(self, name: str) -> str:
        """Create a bucket; returns ``s3://name``."""
        import pyarrow.fs as pafs

        opts = self.storage_options()
        fs = pafs.S3FileSystem(
            access_key=opts["access_key"],
            secret_key=opts["secret_key"],
            region=opts["region"],
            endpoint_override=f"127.0.0.1:{self.port}",
            scheme="http",
            allow_bucket_creation=True,
        )
        fs.create_dir(name)
        return f"s3://{name}"

    def __enter__(self) -> LocalS3Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@contextmanager
def patched_env(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the block and restore them after."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
