"""Start-up of commands that run no policy network (issue 14 item 9), as ratios in one run.

Each command runs as `python -m harvest_cli.main ...` in a fresh interpreter (min wall time of
--repeats runs), next to the same command in an interpreter that imports torch first: what the
command would cost if it still imported torch. Also prints whether torch was imported.

Usage: PYTHONPATH=$PWD .venv/bin/python benchmarks/startup.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICY = str(ROOT / "policies" / "paper-4-targets.safetensors")
COMMANDS = [["--help"], ["policy", "inspect", POLICY], ["presets"]]
RUN = (
    "import sys, runpy; {pre}sys.argv = ['harvest', *sys.argv[1:]]; runpy.run_module('harvest_cli.main', "
    "run_name='__main__')"
)
PROBE = (
    "import sys, runpy; sys.argv = ['harvest', *sys.argv[1:]]\ntry:\n    runpy.run_module('harvest_cli.main', "
    "run_name='__main__')\nexcept SystemExit:\n    pass\nsys.stderr.write(str('torch' in sys.modules))"
)


def wall(code: str, argv: list[str], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code, *argv], check=True, capture_output=True, cwd=ROOT)
        best = min(best, time.perf_counter() - start)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    rows = []
    for command in COMMANDS:
        imports = (
            subprocess.run([sys.executable, "-c", PROBE, *command], capture_output=True, text=True, cwd=ROOT)
            .stderr.strip()
            .splitlines()[-1]
        )
        bare = wall(RUN.format(pre=""), command, args.repeats)
        with_torch = wall(RUN.format(pre="import torch; "), command, args.repeats)
        rows.append(
            {
                "command": "harvest " + " ".join(Path(a).name if a == POLICY else a for a in command),
                "imports_torch": imports == "True",
                "wall_s": round(bare, 3),
                "wall_s_if_it_imported_torch": round(with_torch, 3),
                "ratio": round(with_torch / bare, 2),
            }
        )
    print(
        json.dumps(
            {"python_import_torch_s": round(wall("import torch", [], args.repeats), 3), "commands": rows}, indent=2
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
