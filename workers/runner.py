"""The default job a worker runs: a payload in, the SPEC §7 report out, through harvest_core."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from harvest_store.blobs import BlobMissing, BlobStore
from workers.jobs import JobPayload

if TYPE_CHECKING:
    from harvest_core.evaluation.episodes import EpisodeTable
    from harvest_core.policies.bundle import PolicyBundle


class StoredPolicyUnreadable(RuntimeError):
    """The stored file of an accepted policy no longer reads back as that policy: the store was
    damaged, a fault of the server, never the caller's (it was validated when it was uploaded)."""


def read_stored_bundle(blobs: BlobStore, sha256: str) -> PolicyBundle:
    """The bundle of an accepted policy, from its stored file: the one read of it, for the
    workers and the API alike.

    Args:
        blobs: the store the upload was written to.
        sha256: the policy's sha256, its file's name in the store.

    Returns:
        The validated bundle. The file was validated (size included) when it was uploaded and
        is content-addressed, so the upload limit in force now does not apply to it.

    Raises:
        BlobMissing: the store has no such file (a deployment problem: a filesystem store
            not shared by every process, a data dir lost).
        StoredPolicyUnreadable: the file is there but damaged (its bytes no longer hash to
            its name, or no longer validate)."""
    from harvest_core.errors import BundleError
    from harvest_core.policies.bundle import read_bundle

    data = blobs.get(sha256)
    try:
        bundle = read_bundle(data, max_bytes=len(data))
    except BundleError as exc:
        raise StoredPolicyUnreadable(f"the stored file of policy {sha256} no longer validates: {exc}") from None
    if bundle.sha256 != sha256:
        raise StoredPolicyUnreadable(f"the stored file of policy {sha256} hashes to {bundle.sha256}: it was damaged")
    return bundle


class RunJob(Protocol):
    """What a worker calls for each job; tests inject slow or failing ones."""

    def __call__(
        self,
        payload: JobPayload,
        *,
        blobs: BlobStore,
        progress: Callable[[float], None],
        should_cancel: Callable[[], bool],
    ) -> dict[str, Any]: ...


def run_evaluation(
    payload: JobPayload,
    *,
    blobs: BlobStore,
    progress: Callable[[float], None],
    should_cancel: Callable[[], bool],
) -> dict[str, Any]:
    # Imported here so that the queue machinery (and its tests) does not pay for torch.
    from harvest_core.allocation import buffers_kept
    from harvest_core.evaluation.evaluate import evaluate
    from harvest_core.sim.scenario import parse_scenario
    from workers.episodes import keep_episodes

    scenario = parse_scenario(payload.scenario)
    try:
        bundle = read_stored_bundle(blobs, payload.policy_sha256)
    except BlobMissing as exc:
        # Not a HarvestError on purpose: a worker whose store lacks the file (a filesystem
        # store not shared with the API) should let the job be retried by a worker that has
        # it, rather than fail it for good.
        raise RuntimeError(
            f"{exc} (do this worker's HARVEST_BLOB_STORE and HARVEST_DATA_DIR match the API's?)"
        ) from None
    baseline = None
    if payload.baseline is not None:
        from harvest_core.evaluation.baseline import Baseline

        baseline = Baseline.model_validate(payload.baseline)
    tables: list[EpisodeTable] = []
    with buffers_kept():  # a worker's process is ours: freed buffers kept for reuse (harvest_core.allocation)
        report = evaluate(
            scenario,
            bundle,
            attacks=payload.attacks,
            epsilons=payload.epsilons,
            episodes=payload.episodes,
            seed=payload.seed,
            gate=payload.gate,
            attack_settings=payload.attack_settings,
            attack_epsilons=payload.attack_epsilons,
            radius=payload.radius,
            progress=progress,
            should_cancel=should_cancel,
            reference=reference_of(payload, blobs),
            baseline=baseline,
            certify_ect=payload.certify_ect,
            on_episodes=tables.append,
        )
    # Before the report is returned (and the job marked succeeded): a succeeded job's episodes
    # are there to read.
    keep_episodes(blobs, report, tables)
    return report


def reference_of(payload: JobPayload, blobs: BlobStore) -> Callable[[Any], Any] | None:
    """What evaluate's `reference` argument is for this payload: the cached best known plan."""
    if not payload.reference:
        return None
    from workers.reference_cache import cached_reference

    def reference(scenario: Any) -> Any:
        return cached_reference(blobs, scenario, payload.scenario_sha256)

    return reference
