"""The PostgreSQL store of replicas (service/store/postgres.py) on a throw-away server: the one repository
behaves as over SQLite, the build queue's claims skip locked rows and honour leases, and change notices
reach a listener."""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest

from service.store.db import Database
from service.store.postgres import ChangeListener, LeaseLost, PostgresDatabase, SharedBuildQueue
from service.store.repository import EMBEDDING, FAILED, INTERRUPTED_REASON, READY, Repository


def _object(repository: Repository, n: int) -> str:
    object_id = f"{n:032x}"
    repository.create_object(object_id=object_id, job_id=f"{n + 1000:032x}", name=f"object {n}", mesh_ext="ply",
                             units="mm", views="upper-0", inplane_step_deg=360.0, mesh_info={"faces": n},
                             warnings=["w"])
    return object_id


def _comparable(record) -> dict:
    return {k: v for k, v in dataclasses.asdict(record).items() if k not in ("created_at", "updated_at")}


@pytest.fixture
def shared(postgres_url):
    db = PostgresDatabase(postgres_url)
    repository = Repository(db)
    yield db, repository
    db.close()


def test_the_repository_answers_the_same_over_postgres_and_sqlite(shared, tmp_path):
    _, on_postgres = shared
    on_sqlite = Repository(Database(tmp_path / "posebank.sqlite3"))
    answers = []
    for repository in (on_postgres, on_sqlite):
        ids = [_object(repository, n) for n in range(3)]
        repository.set_object_status(object_id=ids[0], status=EMBEDDING, progress=0.5)
        repository.set_progress(object_id=ids[0], progress=0.75)
        repository.set_object_status(object_id=ids[1], status=READY, progress=1.0, template_count=16,
                                     model_hash="ab" * 32)
        repository.set_object_status(object_id=ids[2], status=FAILED, reason="broken")
        assert repository.delete_object(object_id=ids[2]) and not repository.delete_object(object_id=ids[2])
        job = repository.get_job(job_id=repository.get_object(object_id=ids[1]).job_id)
        answers.append(([_comparable(r) for r in repository.list_objects()],
                        [_comparable(r) for r in repository.list_objects(status=READY)],
                        repository.count_by_status(), (job.status, job.progress, job.finished_at is not None)))
    assert answers[0] == answers[1]
    assert answers[0][3] == ("done", 1.0, True)


def test_claims_skip_a_held_job_and_leases_are_exclusive(shared):
    db, repository = shared
    queue = SharedBuildQueue(db, repository, lease_s=30, max_attempts=2)
    first, second = _object(repository, 1), _object(repository, 2)
    assert queue.waiting() == 2
    claim = queue.claim("w1")
    assert claim.object_id == first and claim.attempt == 1 and claim.views == "upper-0"

    # w1 holds its job's row (as while committing); another worker's claim is not blocked by it
    holding, release = threading.Event(), threading.Event()

    def hold():
        with queue.holding(claim.job_id, "w1"):
            holding.set()
            release.wait(10)

    holder = threading.Thread(target=hold)
    holder.start()
    assert holding.wait(10)
    started = time.monotonic()
    other = queue.claim("w2")
    assert other.object_id == second and time.monotonic() - started < 2
    release.set()
    holder.join()

    assert queue.claim("w3") is None and queue.waiting() == 0
    assert queue.renew(claim.job_id, "w1") and not queue.renew(claim.job_id, "w2")
    with pytest.raises(LeaseLost), queue.holding(claim.job_id, "w2"):
        pass
    # a deleted object's job is gone: its worker learns it at the next renewal
    repository.delete_object(object_id=second)
    assert not queue.renew(other.job_id, "w2")


def test_an_expired_lease_is_claimed_again_then_failed_after_max_attempts(shared):
    db, repository = shared
    now = [1_000_000.0]  # the leases' clock, moved by the test
    queue = SharedBuildQueue(db, repository, lease_s=30, max_attempts=2, clock=lambda: now[0])
    object_id = _object(repository, 1)
    first = queue.claim("dead")
    now[0] += 29
    assert queue.claim("alive") is None and queue.waiting() == 0  # the lease still runs
    now[0] += 2
    assert queue.waiting() == 1
    again = queue.claim("alive")
    assert (again.job_id, again.attempt) == (first.job_id, 2)
    assert not queue.renew(first.job_id, "dead")
    with pytest.raises(LeaseLost), queue.holding(first.job_id, "dead"):
        pass
    now[0] += 20
    assert queue.renew(again.job_id, "alive")  # renewed: runs 30 s from now
    now[0] += 29
    assert queue.claim("third") is None and queue.waiting() == 0
    now[0] += 2
    assert queue.claim("third") is None  # two attempts spent: failed, not claimed
    record = repository.get_object(object_id=object_id)
    assert record.status == FAILED and INTERRUPTED_REASON in record.reason


def test_a_released_job_is_claimed_at_once_without_spending_an_attempt(shared):
    db, repository = shared
    queue = SharedBuildQueue(db, repository, lease_s=60, max_attempts=1)
    _object(repository, 1)
    claim = queue.claim("stopping")
    queue.release(claim.job_id, "stopping")
    again = queue.claim("next")
    assert (again.job_id, again.attempt) == (claim.job_id, 1)


def test_change_notices_and_resyncs_reach_the_listener(shared):
    db, repository = shared
    received: list[str | None] = []
    listener = ChangeListener(db, received.append, resync_s=0.5)
    listener.start()
    try:
        deadline = time.monotonic() + 10
        while None not in received and time.monotonic() < deadline:  # listening
            time.sleep(0.05)
        object_id = _object(repository, 1)
        repository.set_object_status(object_id=object_id, status=EMBEDDING, progress=0.5)
        repository.set_object_status(object_id=object_id, status=READY, progress=1.0)
        repository.delete_object(object_id=object_id)
        expected = [f"queued:{object_id}", f"ready:{object_id}", f"deleted:{object_id}"]
        while [p for p in received if p] != expected and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [p for p in received if p] == expected  # no notice for a build's progress
        resyncs = received.count(None)
        time.sleep(1.2)
        assert received.count(None) > resyncs
    finally:
        listener.stop()


def test_a_replica_resyncs_a_change_whose_notice_it_missed(app_factory, postgres_url, tmp_path):
    """A change written without a notice (as if the notice were lost) is picked up by the periodic resync."""
    import psycopg
    from service_helpers import box_ply, png_bytes, register, sample_image, wait_status

    client = app_factory(data_dir=tmp_path / "banks", database_url=postgres_url, sync_interval_s=1.0)
    created = register(client, box_ply(), "box")
    assert wait_status(client, created["id"])["status"] == "ready"
    query = {"image": ("q.png", png_bytes(sample_image()))}

    def served() -> bool:
        response = client.post("/pose", files=query, data={"object_ids": created["id"]})
        assert response.status_code in (200, 409), response.text
        return response.status_code == 200

    deadline = time.monotonic() + 30  # ready first, then served (by the sync after the commit)
    while not served() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert served()
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute("UPDATE objects SET status = 'failed', reason = 'by hand' WHERE id = %s", (created["id"],))
    deadline = time.monotonic() + 10
    while served() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not served(), "the replica still serves an object the database no longer marks ready"


def test_a_replica_that_stops_mid_build_hands_the_job_back(app_factory, postgres_url, tmp_path, monkeypatch):
    import psycopg
    from service_helpers import cylinder_ply, register, wait_status

    client = app_factory(data_dir=tmp_path / "banks", database_url=postgres_url)
    runtime = client.app.state.runtime
    # on the class: the build thread loads a model session of its own at its first build
    model_class, jobs = type(runtime.engine.model), runtime.objects.jobs
    embed, building, calls = model_class.embed, {}, []

    def embed_once_cancelled(*args, **kwargs):
        # After its first view (which puts the build in "embedding"), the build waits until the stop below has
        # cancelled it (20 s at most): otherwise a build quick enough, or a stop slow enough on a loaded machine,
        # finishes it first and there is nothing to hand back.
        calls.append(1)
        deadline = time.monotonic() + 20
        while (len(calls) > 1 and time.monotonic() < deadline
               and not ("id" in building and jobs._is_cancelled(building["id"]))):
            time.sleep(0.01)
        return embed(*args, **kwargs)

    monkeypatch.setattr(model_class, "embed", embed_once_cancelled)
    created = register(client, cylinder_ply(), "cylinder", views="upper-1")
    building["id"] = created["id"]
    assert wait_status(client, created["id"], statuses=("embedding", "ready", "failed"))["status"] == "embedding"
    client.__exit__(None, None, None)  # a graceful stop, as on SIGTERM
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        row = conn.execute("SELECT lease_owner, attempts, finished_at FROM jobs WHERE object_id = %s",
                           (created["id"],)).fetchone()
    assert row == (None, 0, None)  # claimable at once by another replica, no attempt spent
    assert not (tmp_path / "banks" / "objects" / created["id"] / "bank.npz").exists()


def test_a_replica_holds_at_most_pool_size_connections(postgres_url):
    import psycopg

    db = PostgresDatabase(postgres_url, pool_size=2)
    done: list[int] = []
    try:
        threads = [threading.Thread(target=lambda: done.append(len(db.query("SELECT pg_sleep(0.2)"))))
                   for _ in range(6)]
        for thread in threads:
            thread.start()
        seen = []
        with psycopg.connect(postgres_url) as probe:
            while any(thread.is_alive() for thread in threads):
                seen.append(probe.execute("SELECT COUNT(*) FROM pg_stat_activity WHERE datname = current_database()"
                                          " AND pid <> pg_backend_pid()").fetchone()[0])
                time.sleep(0.02)
        for thread in threads:
            thread.join()
        assert done == [1] * 6 and seen and max(seen) <= 2, seen
    finally:
        db.close()


def test_an_unreachable_database_fails_start_up():
    from psycopg_pool import PoolTimeout

    with pytest.raises(PoolTimeout):
        PostgresDatabase("postgresql://posebank@127.0.0.1:1/posebank", connect_timeout_s=1.0)


@pytest.mark.slow
def test_a_replica_rides_out_a_database_outage(app_factory, tmp_path):
    """While its database is down a replica answers /pose for what it serves and 503 for what needs the
    database; once it is back, the replica builds and serves again (its listener reconnected)."""
    from postgres_server import PostgresServer
    from service_helpers import AUTH, assert_error, box_ply, png_bytes, register, sample_image, wait_status

    server = PostgresServer()  # its own: this test stops it
    try:
        server.start()
        client = app_factory(data_dir=tmp_path / "banks", database_url=server.create_database(),
                             sync_interval_s=1.0)
        query = {"image": ("q.png", png_bytes(sample_image()))}

        def served(object_id: str) -> bool:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if client.post("/pose", files=query, data={"object_ids": object_id}).status_code == 200:
                    return True
                time.sleep(0.2)
            return False

        box = register(client, box_ply(), "box")
        assert wait_status(client, box["id"])["status"] == "ready" and served(box["id"])
        server.kill()
        assert client.post("/pose", files=query, data={"object_ids": box["id"]}).status_code == 200
        assert_error(client.get("/objects", headers=AUTH), 503, "store_unavailable")
        server.start()
        deadline = time.monotonic() + 60
        while client.get("/objects", headers=AUTH).status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.5)
        cube = register(client, box_ply((30.0, 30.0, 30.0)), "cube")
        assert wait_status(client, cube["id"])["status"] == "ready" and served(cube["id"])
    finally:
        server.stop()
