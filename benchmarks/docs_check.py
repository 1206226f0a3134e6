"""Run the command blocks of README.md and docs/*.md and compare the figures they quote.

    python benchmarks/docs_check.py                          # every block of every document
    python benchmarks/docs_check.py README.md docs/ci.md     # some documents
    python benchmarks/docs_check.py docs/reports.md:3        # one block (by its first line)
    python benchmarks/docs_check.py --list                   # what would run, what is not and why
    nice -n 15 python benchmarks/docs_check.py --outputs /tmp/docs-check   # keep what each block printed

Every fenced block in a command language (sh, bash, console, shell, python, yaml) is run or
marked as not run with a reason; other blocks (json, nginx, unlabelled text) are not commands.

- A shell block with lines starting `$ ` is a transcript: each `$ ` line is a command (a
  trailing backslash continues it) and the lines after it, up to the next `$ `, are what the
  document says it prints. A block without `$ ` lines runs as one bash script (`set -e`); a
  python block runs with the environment's python. Either must exit 0.
- An unlabelled block, or a Markdown table, marked `<!-- docs-check: output -->` is what the
  command block before it printed (stdout and stderr together).
- A quoted line must be printed as a line of the same words (whitespace is free, `…` stands for
  any run of non-blank characters, ` #` starts commentary) with the same numbers: exact to the
  decimals quoted by default (deterministic ECTs, intervals, percentages); `tolerance R` allows
  a relative band R (timings, which should be ratios); `ignore REGEX` leaves what the regex
  matches in a quoted line uncompared.

Directives go in an HTML comment on the line before the block, several separated by `;` (a
skip's reason is the whole rest of the comment):
`<!-- docs-check: skip REASON -->`, `<!-- docs-check: tolerance 0.25; ignore in \\d+ s -->`,
`<!-- docs-check: output; tolerance 0.1 -->`.

The blocks of one document run in order like one terminal session: shell variables and the
working directory carry from a block to the next; the first starts at the repository root with
.venv/bin first on PATH. Blocks that need the service (curl, `$API`, `harvest remote`) get one
that this script starts itself (`harvest serve`, two workers, SQLite in a temporary folder, a
free port written over the documents' 127.0.0.1:8000; HARVEST_DATABASE_URL points at its
database); `--no-server` skips them instead. A file a block leaves in the checkout, or a tracked
file it changes, fails the block: doc commands write to a temporary folder.

Exit status: 0 when every block that ran passed, 1 when a figure is stale, a block fails or a
command block is neither runnable nor marked skip, 2 on bad usage.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from docs_figures import stale_figures  # noqa: E402 - a sibling script's module

REPO = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```\s*([\w+-]*)\s*$")
SHELL, PYTHON = {"sh", "bash", "console", "shell"}, {"python", "py"}
UNRUNNABLE = {"yaml", "yml"}  # commands inside a CI job's configuration: a skip reason is required
# Commands that do not return (the service in the foreground) or that install or run the suite:
# a block with one of them needs a skip reason too.
NEVER_RUN = re.compile(r"^\s*(make (run|test|install)|harvest serve|pip install)\b", re.MULTILINE)
DIRECTIVE = re.compile(r"<!--\s*docs-check:\s*(.*?)\s*-->")
SERVER_NEEDS = ("$API", "curl ", "harvest remote", "HARVEST_TOKEN", "127.0.0.1:8000")
DOCUMENTED_ADDRESS = "127.0.0.1:8000"
MARKER = "@@docs-check: next command@@"
LITTER_EXEMPT = ("__pycache__/", ".pytest_cache/", ".ruff_cache/", ".hypothesis/")


@dataclass
class Block:
    """One fenced block and what its directives say."""

    path: Path
    line: int
    lang: str
    text: str
    tolerance: float = 0.0
    ignore: list[str] = field(default_factory=list)
    skip: str | None = None
    output_of_previous: bool = False
    steps: list[tuple[str, str]] = field(default_factory=list)  # transcript: (command, quoted output)

    @property
    def where(self) -> str:
        path = self.path.relative_to(REPO) if self.path.is_relative_to(REPO) else self.path
        return f"{path}:{self.line}"

    @property
    def kind(self) -> str:
        if self.output_of_previous:
            return "output"
        if self.lang in SHELL or self.lang in PYTHON:
            return "command"
        return "unrunnable" if self.lang in UNRUNNABLE else "text"

    @property
    def unrunnable_why(self) -> str | None:
        if self.kind == "unrunnable":
            return f"a {self.lang} block with commands"
        if self.kind == "command" and (m := NEVER_RUN.search(self.text)) is not None:
            return f"`{m.group(1)}` does not return or installs"
        return None


def apply_directives(block: Block, comment: str) -> None:
    """Set a block's options from the text of its `docs-check:` comment.

    Raises:
        ValueError: an unknown directive or a tolerance that is not a number.
    """
    if comment.startswith("skip"):  # the reason is the rest, semicolons and all
        block.skip = comment.removeprefix("skip").strip() or "marked skip"
        return
    for part in (p.strip() for p in comment.split(";")):
        word, _, rest = part.partition(" ")
        if word == "tolerance":
            block.tolerance = float(rest)
        elif word == "ignore":
            block.ignore.append(rest.strip())
        elif word == "output":
            block.output_of_previous = True
        elif word:
            raise ValueError(f"{block.where}: unknown docs-check directive {word!r}")


def blocks_of(path: Path) -> list[Block]:
    """The fenced blocks of one Markdown file, with their directives."""
    lines = path.read_text(encoding="utf-8").splitlines()
    found, i = [], 0
    while i < len(lines):
        if (d := DIRECTIVE.search(lines[i])) is not None and i + 1 < len(lines) and lines[i + 1].startswith("|"):
            end = i + 1
            while end < len(lines) and lines[end].startswith("|"):
                end += 1
            table = Block(path, i + 2, "table", "\n".join(lines[i + 1 : end]))
            apply_directives(table, d.group(1))
            found.append(table)
            i = end
            continue
        if (m := FENCE.match(lines[i].strip())) is None:
            i += 1
            continue
        start, body = i + 1, []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i])
            i += 1
        block = Block(path, start, m.group(1).lower(), "\n".join(body))
        before = lines[start - 2] if start >= 2 else ""
        if (d := DIRECTIVE.search(before)) is not None:
            apply_directives(block, d.group(1))
        if block.lang in SHELL and any(line.startswith("$ ") for line in body):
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


def checkout_state() -> dict[str, str]:
    """Untracked, ignored and changed paths of the checkout, with their git status and change
    time (a file changed again after an earlier uncommitted change counts too)."""
    out = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all", "--ignored=matching"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    state = {}
    for line in out.stdout.splitlines():
        path = line[3:]
        if not any(e in path for e in LITTER_EXEMPT):
            stat = (REPO / path).lstat() if (REPO / path).exists() else None
            state[path] = f"{line[:2]} {stat.st_mtime_ns if stat else '-'}"
    return state


class Session:
    """The shell state one document's blocks share, and the service its blocks may need."""

    def __init__(self, scratch: Path, env: dict[str, str], server: Server | None) -> None:
        self.state = scratch / "state.sh"
        self.state.write_text(f"cd {shlex.quote(str(REPO))}\n")
        self.env, self.server = env, server

    def script(self, body: str) -> str:
        """The bash text that runs `body` in the session and saves the state after it."""
        save = (
            "__docs_check_save() { for __v in $(compgen -v); do case $__v in BASH*|EUID|PPID|UID|SHELLOPTS|"
            "FUNCNAME|GROUPS|PIPESTATUS|RANDOM|SRANDOM|SECONDS|LINENO|SHLVL|PWD|OLDPWD|_|COMP*|DIRSTACK|"
            "HIST*|EPOCH*|__*) ;; *) declare -p $__v 2>/dev/null;; esac; done > "
            f"{shlex.quote(str(self.state))}; printf 'cd %q\\n' \"$PWD\" >> {shlex.quote(str(self.state))}; }}\n"
            "trap __docs_check_save EXIT\n"
        )
        return f"source {shlex.quote(str(self.state))} 2>/dev/null\n{save}{body}"


class Server:
    """`harvest serve` (as `make run` starts it) on a free port, for the blocks that need one."""

    def __init__(self, workdir: Path) -> None:
        from serve_stack import Serve

        self.serve = Serve(workdir, None, workers=2)
        self.address = self.serve.base.removeprefix("http://")
        self.serve.start(timeout=900)  # two workers importing torch on a loaded machine

    def stop(self) -> None:
        self.serve.stop()


def command_text(block: Block, session: Session) -> str:
    """What bash runs for a block (the documented address replaced by the started server's)."""
    if block.steps:  # one shell, a marker line between the commands' outputs; $? carries over
        body = "exec 2>&1\n" + "\n".join(f"{c}\n__s=$?; echo '{MARKER}'; (exit $__s)" for c, _ in block.steps)
    elif block.lang in PYTHON:
        body = f"python - <<'__DOCS_CHECK_PY__'\n{block.text}\n__DOCS_CHECK_PY__"
    else:
        body = "set -e\n" + block.text
    if session.server is not None:
        body = body.replace(DOCUMENTED_ADDRESS, session.server.address)
    return session.script(body)


def run_block(block: Block, session: Session, timeout: float) -> tuple[list[str], str]:
    """Run one command block; (the problems found, empty when it passed; what it printed)."""
    before = checkout_state()
    # Its own process group, so that a timeout stops what the block started, not bash alone.
    proc = subprocess.Popen(
        ["bash", "-c", command_text(block, session)],
        cwd=REPO,
        env=session.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return [f"timed out after {timeout:g} s"], ""
    done = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    printed, problems = done.stdout + done.stderr, []
    if block.steps:
        for (_, quoted), actual in zip(block.steps, printed.split(MARKER + "\n"), strict=False):
            problems += stale_figures(quoted, actual, block.tolerance, block.ignore)
    elif done.returncode != 0:
        tail = printed.strip().splitlines()[-1:] or [""]
        problems.append(f"exit {done.returncode}: {tail[0][:300]}")
    after = checkout_state()
    litter = sorted(p for p, s in after.items() if before.get(p) != s)
    if litter:
        problems.append(f"left files in the checkout or changed tracked ones: {', '.join(litter[:5])}")
    return problems, printed


def needs_server(block: Block) -> bool:
    return any(n in block.text for n in SERVER_NEEDS)


def check_document(path: Path, blocks: list[Block], args: argparse.Namespace, ctx: dict) -> tuple[int, int]:
    """Run one document's blocks in order; (blocks run, blocks failed)."""
    session = Session(Path(tempfile.mkdtemp(dir=ctx["scratch"])), ctx["env"], None)
    ran = failed = 0
    printed, previous_ran = "", False
    for block in blocks:
        reason = block.skip
        if block.kind == "text":
            continue
        if block.kind == "output":
            if reason is None and not previous_ran:
                reason = "the block it quotes did not run, or failed"
        elif reason is None and block.unrunnable_why is not None:
            print(f"{block.where}: FAIL: {block.unrunnable_why}: it needs a skip directive with a reason")
            failed += 1
            continue
        elif reason is None and needs_server(block) and args.no_server:
            reason = "needs the service (--no-server)"
        if args.only and block.line not in args.only.get(path, {block.line}):
            reason = reason or "not selected"
        if f"{block.where}" in args.exclude:
            reason = reason or "excluded (--exclude)"
        if reason is not None or args.list:
            print(f"{block.where}: {'not run: ' + reason if reason else 'would run'}")
            previous_ran = previous_ran if block.kind == "output" else reason is None
            continue
        if block.kind == "output":
            problems = stale_figures(block.text, printed, block.tolerance, block.ignore)
        else:
            if needs_server(block) and session.server is None:
                ctx["server"] = ctx.get("server") or Server(Path(tempfile.mkdtemp(dir=ctx["scratch"])))
                session.server = ctx["server"]
                session.env = {**session.env, "HARVEST_DATABASE_URL": session.server.serve.env["HARVEST_DATABASE_URL"]}
                print(f"docs_check: harvest serve on {session.server.address} (the documents say {DOCUMENTED_ADDRESS})")
            problems, printed = run_block(block, session, args.timeout)
            previous_ran = not problems  # a failed block's output is not compared: it is one failure
            if args.outputs is not None:
                args.outputs.mkdir(parents=True, exist_ok=True)
                (args.outputs / f"{block.where.replace('/', '_')}.txt").write_text(printed)
        ran += 1
        failed += bool(problems)
        print(f"{block.where}: {'STALE: ' + '; '.join(problems) if problems else 'ok'}", flush=True)
    return ran, failed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "files", nargs="*", help="Markdown files; FILE:LINE for one block (default: README.md, docs/*.md)"
    )
    parser.add_argument("--list", action="store_true", help="list the blocks and why some are not run; run nothing")
    parser.add_argument("--no-server", action="store_true", help="skip the blocks that need the service")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per block")
    parser.add_argument("--exclude", action="append", default=[], metavar="FILE:LINE", help="a block not to run")
    parser.add_argument("--outputs", type=Path, metavar="DIR", help="keep what each block printed in DIR")
    args = parser.parse_args(argv)
    selected: dict[Path, set[int]] = {}
    files: list[Path] = []
    for item in args.files:
        name, _, line = item.partition(":") if re.search(r":\d+$", item) else (item, "", "")
        path = Path(name).resolve()
        files += [path] if path not in files else []
        if line:
            selected.setdefault(path, set()).add(int(line))
    files = files or [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    args.only = selected
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        print(f"docs_check: no such file: {', '.join(missing)}", file=sys.stderr)
        return 2
    try:
        documents = [(path, blocks_of(path)) for path in files]
    except ValueError as exc:
        print(f"docs_check: {exc}", file=sys.stderr)
        return 2
    env = {**os.environ, "PATH": f"{REPO / '.venv' / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"}
    # This checkout's code, whichever checkout the environment was installed from (editable).
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    env.pop("HARVEST_DATABASE_URL", None)
    ran = failed = 0
    with tempfile.TemporaryDirectory(prefix="docs-check-") as scratch:
        ctx: dict = {"scratch": scratch, "env": env}
        try:
            for path, blocks in documents:
                r, f = check_document(path, blocks, args, ctx)
                ran, failed = ran + r, failed + f
        finally:
            if ctx.get("server") is not None:
                ctx["server"].stop()
    if not args.list:
        print(f"docs_check: {ran - failed} of {ran} blocks ok")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
