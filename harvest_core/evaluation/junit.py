"""JUnit XML of a report's gate verdict, so CI systems (GitLab, Jenkins, GitHub test
reporters) show each gate check as a test: one <testcase> per check, with a <failure> when it
did not pass. Built with xml.etree, which escapes every attribute and text for us."""

from __future__ import annotations

import io
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from harvest_core.errors import EvaluationError
from harvest_wire.report import NOMINAL

SUITE_NAME = "harvest.gate"


def _case_name(check: Mapping[str, Any]) -> str:
    # Unique within a report: one check per (condition, metric).
    if check["attack"] == NOMINAL:
        return f"nominal: {check['metric']}"
    return f"{check['attack']} eps={float(check['epsilon']):g}: {check['metric']}"


def junit_element(report: Mapping[str, Any]) -> ET.Element:
    """The <testsuites> element for a report dict (SPEC §7 with a gate)."""
    gate = report.get("gate")
    if not gate:
        raise EvaluationError("the report has no gate verdict to write as JUnit; evaluate with a gate")
    checks = list(gate["checks"])
    failures = sum(1 for c in checks if not c["passed"])
    counts = {"tests": str(len(checks)), "failures": str(failures), "errors": "0", "skipped": "0"}
    root = ET.Element("testsuites", {"name": "harvest", **counts})
    # No timestamp or hostname: the same report gives the same file, byte for byte.
    suite = ET.SubElement(root, "testsuite", {"name": SUITE_NAME, **counts, "time": "0"})
    properties = ET.SubElement(suite, "properties")
    for key in ("scenario_sha256", "policy_sha256", "seed", "episodes", "version", "ci_method"):
        if key in report:
            ET.SubElement(properties, "property", {"name": key, "value": str(report[key])})
    ET.SubElement(properties, "property", {"name": "gate_passed", "value": str(bool(gate["passed"])).lower()})
    # The gate that applied, threshold by threshold, so a CI page says what was checked.
    for key, value in (gate.get("thresholds") or {}).items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        ET.SubElement(properties, "property", {"name": f"gate.{key}", "value": text})
    for check in checks:
        case = ET.SubElement(
            suite,
            "testcase",
            {
                "classname": f"{SUITE_NAME}.{check['attack']}",
                "name": _case_name(check),
                "time": "0",
            },
        )
        if not check["passed"]:
            failure = ET.SubElement(case, "failure", {"message": check["message"], "type": "GateCheckFailed"})
            failure.text = (
                f"metric: {check['metric']}\nvalue: {check['value']}\nthreshold: {check['threshold']}\n"
                f"attack: {check['attack']}\nepsilon: {check['epsilon']}\n{check['message']}\n"
            )
        else:
            ET.SubElement(case, "system-out").text = check["message"]
    return root


def junit_xml(report: Mapping[str, Any]) -> bytes:
    """The JUnit XML document (UTF-8, with its declaration) of a report dict with a gate: what
    `harvest evaluate --junit`, `harvest remote evaluate --junit` and the API's /junit return."""
    tree = ET.ElementTree(junit_element(report))
    ET.indent(tree)
    out = io.BytesIO()
    tree.write(out, encoding="utf-8", xml_declaration=True)
    return out.getvalue()


def write_junit(report: Mapping[str, Any], path: str | Path) -> None:
    """Write the gate checks of a report dict as a JUnit XML file at path (UTF-8)."""
    data = junit_xml(report)
    try:
        with open(path, "wb") as handle:
            handle.write(data)
    except OSError as exc:
        # One line for the CLI's exit-2 path, not a traceback.
        raise EvaluationError(f"cannot write JUnit file {str(path)!r}: {exc.strerror or exc}") from None
