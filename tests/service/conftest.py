"""Fixtures for the REST service tests: the real engine and default model, tiny template sets."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from postgres_server import PostgresServer, PostgresUnavailable
from service_helpers import box_ply, make_settings, register, wait_status

from service.app import create_app

# moto accepts any credentials; set so that boto3 never looks further (a profile, instance metadata).
S3_TEST_ENV = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
               "AWS_CONFIG_FILE": "/dev/null", "AWS_SHARED_CREDENTIALS_FILE": "/dev/null",
               "AWS_EC2_METADATA_DISABLED": "true"}


@pytest.fixture
def app_factory(tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """Start apps (lifespan included) on a data dir; all are closed at teardown."""
    clients: list[TestClient] = []

    def start(data_dir: Path | None = None, wait_ready: bool = True, **overrides) -> TestClient:
        client = TestClient(create_app(make_settings(data_dir or tmp_path / "data", **overrides)))
        client.__enter__()
        clients.append(client)
        if wait_ready:
            assert client.app.state.runtime.wait_ready(timeout=60)
        return client

    yield start
    for client in reversed(clients):
        client.__exit__(None, None, None)


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Iterator[tuple[TestClient, dict]]:
    """One app shared by a module's read-only tests, with a box registered and ready."""
    data_dir = tmp_path_factory.mktemp("served")
    with TestClient(create_app(make_settings(data_dir))) as client:
        assert client.app.state.runtime.wait_ready(timeout=60)
        created = register(client, box_ply(), "box")
        info = wait_status(client, created["id"])
        assert info["status"] == "ready", info
        yield client, info


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """One throw-away PostgreSQL server for the session (postgres_server.py). It failing to start fails the
    tests that need it, with its log; they are never skipped."""
    try:
        server = PostgresServer()
        server.start()
    except PostgresUnavailable as exc:
        pytest.fail(f"PostgreSQL could not be started for the replica tests: {exc}", pytrace=False)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def postgres_url(postgres_server: PostgresServer) -> str:
    """A fresh, empty database for one test."""
    return postgres_server.create_database()


@pytest.fixture(scope="session")
def moto_endpoint() -> Iterator[str]:
    """moto's S3 server on a free loopback port for the session: a real HTTP S3 endpoint (no AWS here)."""
    from moto.server import ThreadedMotoServer
    from service_helpers import free_port

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()


@pytest.fixture
def s3_bucket(moto_endpoint: str, monkeypatch) -> dict:
    """A fresh bucket on the moto server, and the credentials boto3's standard chain finds (environment
    variables, which the replica processes inherit): {"endpoint", "bucket", "url" (s3://bucket/posebank),
    "client" (a boto3 client to inspect the bucket)}."""
    import uuid

    import boto3

    for name, value in S3_TEST_ENV.items():
        monkeypatch.setenv(name, value)
    client = boto3.client("s3", endpoint_url=moto_endpoint)
    bucket = f"posebank-test-{uuid.uuid4().hex[:12]}"
    client.create_bucket(Bucket=bucket)
    return {"endpoint": moto_endpoint, "bucket": bucket, "url": f"s3://{bucket}/posebank", "client": client}
