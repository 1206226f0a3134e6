"""Fair claims across owners and the per-owner quota on unfinished jobs, on SQLite and
PostgreSQL: one owner's flood of jobs does not keep another owner's job waiting."""

from __future__ import annotations

import pytest

from tests.workers.job_helpers import make_payload
from workers.jobs import JobStatus
from workers.store import JobStore, QuotaExceeded

FLOOD, OTHER, THIRD = "key_flood", "key_other", "key_third"


def _claim_owner(store: JobStore) -> str:
    claim = store.claim("w", 30)
    assert claim is not None
    assert store.finish(claim.job.id, claim.lease_token, JobStatus.SUCCEEDED, result={})
    return claim.job.owner


def test_a_flood_does_not_delay_another_owners_job(store: JobStore) -> None:
    flood = [store.enqueue(owner=FLOOD, payload=make_payload(i))[0].id for i in range(20)]
    first = store.claim("w1", 30)
    assert first is not None and first.job.id == flood[0]  # nobody served yet: the oldest job
    late, _ = store.enqueue(owner=OTHER, payload=make_payload(99))  # after all 20 of them
    second = store.claim("w2", 30)
    assert second is not None and second.job.id == late.id  # not flood[1]
    third = store.claim("w3", 30)
    assert third is not None and third.job.id == flood[1]  # FIFO within the flooding owner


def test_claims_rotate_across_owners_fifo_within_each(store: JobStore) -> None:
    ids = {
        owner: [store.enqueue(owner=owner, payload=make_payload(i))[0].id for i in range(3)]
        for owner in (FLOOD, OTHER, THIRD)
    }
    order = []
    for _ in range(9):
        claim = store.claim("w", 30)
        assert claim is not None
        order.append(claim.job.id)
        store.finish(claim.job.id, claim.lease_token, JobStatus.SUCCEEDED, result={})
    owners = {job_id: owner for owner, owned in ids.items() for job_id in owned}
    assert [owners[j] for j in order] == [FLOOD, OTHER, THIRD] * 3
    for owner, owned in ids.items():
        assert [j for j in order if owners[j] == owner] == owned


def test_a_new_owner_goes_before_one_served_already(store: JobStore) -> None:
    for i in range(5):
        store.enqueue(owner=FLOOD, payload=make_payload(i))
    assert _claim_owner(store) == FLOOD
    assert _claim_owner(store) == FLOOD  # alone in the queue, it gets every worker
    store.enqueue(owner=OTHER, payload=make_payload(9))
    assert _claim_owner(store) == OTHER


def test_quota_on_unfinished_jobs(store: JobStore) -> None:
    for i in range(3):
        store.enqueue(owner=FLOOD, payload=make_payload(i), max_pending=3)
    with pytest.raises(QuotaExceeded) as exc:
        store.enqueue(owner=FLOOD, payload=make_payload(3), max_pending=3)
    assert (exc.value.pending, exc.value.limit) == (3, 3)
    store.enqueue(owner=OTHER, payload=make_payload(3), max_pending=3)  # per owner
    claim = store.claim("w", 30)  # FLOOD's oldest; a running job still counts
    assert claim is not None and claim.job.owner == FLOOD
    with pytest.raises(QuotaExceeded):
        store.enqueue(owner=FLOOD, payload=make_payload(3), max_pending=3)
    store.finish(claim.job.id, claim.lease_token, JobStatus.SUCCEEDED, result={})
    store.enqueue(owner=FLOOD, payload=make_payload(4), max_pending=3)  # one finished: room for one


def test_a_retry_of_an_accepted_job_is_not_refused_by_the_quota(store: JobStore) -> None:
    job, created = store.enqueue(owner=FLOOD, payload=make_payload(), idempotency_key="k", max_pending=1)
    again, created_again = store.enqueue(owner=FLOOD, payload=make_payload(), idempotency_key="k", max_pending=1)
    assert created and not created_again and again.id == job.id


def test_concurrent_submissions_do_not_overshoot_the_quota(store: JobStore) -> None:
    from concurrent.futures import ThreadPoolExecutor

    def submit(i: int) -> bool:
        try:
            store.enqueue(owner=FLOOD, payload=make_payload(i), max_pending=3)
        except QuotaExceeded:
            return False
        return True

    with ThreadPoolExecutor(8) as pool:
        accepted = list(pool.map(submit, range(16)))
    assert sum(accepted) == 3 and len(store.list(FLOOD)) == 3
