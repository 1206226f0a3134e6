"""An evaluation's report is stored as `Report` serialises it, tagged with report_format() (the
API's GET then returns the text as it is); anything else is stored as before."""

from __future__ import annotations

import json
import math

import pytest

from harvest_core.evaluation.report import Report, report_format
from tests.workers.fake_jobs import gated_report
from tests.workers.job_helpers import make_payload
from workers.jobs import JobStatus, ReportText
from workers.store import JobStore
from workers.worker import InvalidReport, report_text


@pytest.mark.parametrize("passed", [None, True, False])
def test_a_report_is_stored_as_report_serialises_it(store: JobStore, passed: bool | None) -> None:
    report = gated_report(passed)
    stored = report_text(report)
    assert isinstance(stored, ReportText)
    assert stored.text == Report.model_validate(report).model_dump_json(by_alias=True)
    assert (stored.format, stored.gate_passed) == (report_format(), passed)
    job, _ = store.enqueue(owner="key_a", payload=make_payload(1))
    claim = store.claim("w", 30)
    assert claim is not None and store.finish(job.id, claim.lease_token, JobStatus.SUCCEEDED, result=stored)
    read, text = store.get_with_result_json("key_a", job.id) or (None, None)
    assert text == stored.text  # byte for byte, PostgreSQL's json column too
    assert read is not None and (read.result_format, read.gate_passed) == (report_format(), passed)
    done = store.get("key_a", job.id)
    assert done is not None and done.result == json.loads(stored.text)


def test_what_is_not_a_report_is_refused_naming_why(store: JobStore) -> None:
    """Issue 28, D4: a result that is not a SPEC §7 report (a stand-in's dict, a report with a
    NaN, which would serialise as null where the schema says number) is never stored: the
    worker fails the job with this reason (tests/workers/test_worker_loop.py)."""
    with pytest.raises(InvalidReport, match="not a SPEC §7 report"):
        report_text({"episodes": 4})
    nan = gated_report(True)
    nan["conditions"][0]["degradation"] = math.nan
    with pytest.raises(InvalidReport, match=r"conditions\[0\]\.degradation is not a finite number"):
        report_text(nan)
