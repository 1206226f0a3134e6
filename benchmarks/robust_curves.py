"""Learning curves of training under disruptions: from the curve CSVs that `harvest train`
writes, the nominal ECT and the disrupted evaluation set's mean ECT per component (and the
adversarial searches' worst cases) against env steps, one panel per run.

    python benchmarks/robust_curves.py --out curves.png [--ymax 70] policies/paper-4-targets-robust.curve.csv ...
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path


def read(path: Path) -> list[dict[str, float]]:
    with path.open() as fh:
        return [{k: float(v) if v != "" else math.nan for k, v in row.items()} for row in csv.DictReader(fh)]


def series(rows: list[dict[str, float]], key: str) -> tuple[list[float], list[float]]:
    points = [(r["env_steps"], r[key]) for r in rows if not math.isnan(r.get(key, math.nan))]
    return [p[0] for p in points], [p[1] for p in points]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("curves", nargs="+", type=Path, help="curve CSVs of runs under --disrupt")
    p.add_argument("--out", type=Path, required=True, help="the PNG to write")
    p.add_argument("--ymax", type=float, default=None, help="top of the ECT axis (default: 3x the lowest nominal ECT)")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.curves), figsize=(6.5 * len(args.curves), 4.5), squeeze=False)
    for ax, path in zip(axes[0], args.curves, strict=True):
        rows = read(path)
        keys = [k for k in rows[0] if k.startswith("eval_") and ":" in k]
        ax.plot(*series(rows, "eval_ect"), "k-", lw=2, label="nominal")
        for key in keys:
            ax.plot(*series(rows, key), lw=1, label=key.removeprefix("eval_"))
        for key in (k for k in rows[0] if k.startswith("worst_")):
            xs, ys = series(rows, key)
            ax.plot(xs, ys, ":", lw=1, label=f"{key.replace('_', ' ')} (search)")
        nominal = [v for v in series(rows, "eval_ect")[1]]
        if nominal:
            ax.set_ylim(min(nominal) - 1, args.ymax if args.ymax is not None else 3 * min(nominal))
        ax.set_title(path.name.removesuffix(".curve.csv"))
        ax.set_xlabel("environment steps (of the fine-tuning)")
        ax.set_ylabel("ECT, deterministic policy")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
