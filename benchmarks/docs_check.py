"""Run the command blocks of README.md and docs/*.md and compare the figures they quote.

    python benchmarks/docs_check.py                       # every block of every document
    python benchmarks/docs_check.py README.md docs/ci.md  # some documents
    python benchmarks/docs_check.py --list                # what would run, and what is skipped

A ```sh (or bash, console) block is one of two kinds:

- a transcript: lines starting with `$ ` are commands (a trailing backslash continues one; they
  run in one shell, so `echo $?` sees the command before) and the lines after each, up to the
  next `$ `, are the output the document quotes (a ` #` and what follows it is commentary). Each
  quoted line must be printed (stdout or stderr) by its command as a line of the same words, and
  its numbers must match within the block's tolerance: relative 2 % by default, or what an HTML
  comment `<!-- docs-check: tolerance 0.1 -->` on the line before the block says;
- a script: the block runs as one bash script and must exit 0.

A block is skipped when the line before it is `<!-- docs-check: skip REASON -->`, and blocks that
need a running server (curl to $API, `harvest remote`, `make run`) are skipped unless
--with-server names one (HARVEST_URL and HARVEST_TOKEN are then set for them). Every block runs
from the repository root with .venv/bin first on PATH; files it leaves in the checkout that git
does not know are reported as litter and fail the block (doc commands write to a scratch folder).

Exit status: 0 when every block that ran passed, 1 when one is stale or fails, 2 on bad usage.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```(sh|bash|console|shell)\s*$")
DIRECTIVE = re.compile(r"<!--\s*docs-check:\s*(skip|tolerance)\s*(.*?)\s*-->")
NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
SERVER_NEEDS = ("$API", "curl ", "harvest remote", "make run", "HARVEST_TOKEN")
DEFAULT_TOLERANCE = 0.02
MARKER = "@@docs-check: next command@@"


@dataclass
class Block:
    path: Path
    line: int
    text: str
    tolerance: float = DEFAULT_TOLERANCE
    skip: str | None = None
    steps: list[tuple[str, str]] = field(default_factory=list)  # transcript: (command, quoted output)

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(REPO) if self.path.is_relative_to(REPO) else self.path}:{self.line}"


def blocks_of(path: Path) -> list[Block]:
    """The shell blocks of one Markdown file, with their directives."""
    lines = path.read_text(encoding="utf-8").splitlines()
    found, i = [], 0
    while i < len(lines):
        if not FENCE.match(lines[i].strip()):
            i += 1
            continue
        start, body = i + 1, []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i])
            i += 1
        block = Block(path, start, "\n".join(body))
        before = lines[start - 2] if start >= 2 else ""
        if (m := DIRECTIVE.search(before)) is not None:
            if m.group(1) == "skip":
                block.skip = m.group(2) or "marked skip"
            else:
                block.tolerance = float(m.group(2))
        if any(line.startswith("$ ") for line in body):
            block.steps = transcript(body)
        found.append(block)
        i += 1
    return found


def transcript(body: list[str]) -> list[tuple[str, str]]:
    """(command, quoted output) pairs of a `$ ` transcript."""
    steps: list[tuple[str, list[str]]] = []
    continuing = False
    for line in body:
        if line.startswith("$ ") or continuing:
            text = line[2:] if line.startswith("$ ") and not continuing else line
            if continuing:
                steps[-1] = (steps[-1][0] + "\n" + text, steps[-1][1])
            else:
                steps.append((text, []))
            continuing = text.rstrip().endswith("\\")
        elif steps:
            steps[-1][1].append(line)
    return [(command, "\n".join(output)) for command, output in steps]


def numbers(text: str) -> list[float]:
    return [float(n) for n in NUMBER.findall(text)]


def skeleton(line: str) -> str:
    """A line's words without its numbers: what identifies it across runs."""
    return " ".join(NUMBER.sub("#", line).split())


def stale_figures(quoted: str, actual: str, tolerance: float) -> list[str]:
    """For each quoted line (commentary left out): the actual line of the same words, and any
    of its numbers off by more than `tolerance` (relative)."""
    printed = {}
    for line in actual.split("\n"):
        line = line.rsplit("\r", 1)[-1]  # what a terminal shows of a progress bar's redrawn line
        printed.setdefault(skeleton(line), line)
    problems = []
    for line in quoted.splitlines():
        line = line.split(" #", 1)[0].strip()
        if not line:
            continue
        found = printed.get(skeleton(line))
        if found is None:
            problems.append(f"not printed any more: {line[:160]!r}")
            continue
        for w, g in zip(numbers(line), numbers(found), strict=True):
            if abs(g - w) > tolerance * max(abs(w), 1e-12):
                problems.append(f"quoted {w:g}, now {g:g} (tolerance {tolerance:.0%}) in {line[:80]!r}")
    return problems


def untracked() -> set[str]:
    out = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all"], cwd=REPO, capture_output=True, text=True, check=False
    )
    return {line[3:] for line in out.stdout.splitlines() if line.startswith("??")}


def run_block(block: Block, env: dict[str, str], timeout: float) -> list[str]:
    """Run one block; the problems found (empty: it passed)."""
    before = untracked()
    problems: list[str] = []
    if block.steps:  # one shell, a marker line between the commands' outputs
        # The marker keeps the command's status for the next one's $?.
        script = "\n".join(f"{command}\n__s=$?; echo '{MARKER}'; (exit $__s)" for command, _ in block.steps)
    else:
        script = "set -e\n" + block.text
    try:
        done = subprocess.run(
            ["bash", "-c", "exec 2>&1\n" + script] if block.steps else ["bash", "-c", script],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return [f"timed out after {timeout:g} s"]
    if block.steps:
        outputs = (done.stdout + done.stderr).split(MARKER + "\n")
        for (_, quoted), actual in zip(block.steps, outputs, strict=False):
            problems += stale_figures(quoted, actual, block.tolerance)
    elif done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or [""]
        problems.append(f"exit {done.returncode}: {tail[0][:300]}")
    litter = sorted(untracked() - before)
    if litter:
        problems.append(f"left files in the checkout: {', '.join(litter[:5])}")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="*", type=Path, help="Markdown files (default: README.md and docs/*.md)")
    parser.add_argument("--list", action="store_true", help="list the blocks and why some are skipped; run nothing")
    parser.add_argument("--with-server", metavar="URL", help="a running harvest server for the blocks that need one")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per command")
    args = parser.parse_args(argv)
    files = [f.resolve() for f in args.files] or [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        print(f"docs_check: no such file: {', '.join(missing)}", file=sys.stderr)
        return 2
    env = {**os.environ, "PATH": f"{REPO / '.venv' / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"}
    if args.with_server:
        env |= {"HARVEST_URL": args.with_server, "API": args.with_server}
    failed = ran = 0
    for path in files:
        for block in blocks_of(path):
            reason = block.skip
            if reason is None and not args.with_server and any(n in block.text for n in SERVER_NEEDS):
                reason = "needs a server (--with-server URL)"
            if reason is not None or args.list:
                print(f"{block.where}: {'skip: ' + reason if reason else 'would run'}")
                continue
            ran += 1
            problems = run_block(block, env, args.timeout)
            failed += bool(problems)
            print(f"{block.where}: {'STALE: ' + '; '.join(problems) if problems else 'ok'}", flush=True)
    if not args.list:
        print(f"docs_check: {ran - failed} of {ran} blocks ok")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
