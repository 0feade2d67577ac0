"""Training-seed-level comparison of two groups of study rows.

`wmgen compare --paired` bootstraps over the 24 evaluation drives: its interval holds the
drives' noise, not the training seed's. This script treats each training seed as one
sample: per seed, the driving score (and recovery) averaged over its drives; per group,
the mean and standard deviation over seeds; between groups, the difference of means and
an exact permutation test over the seed labels (all splits of the pooled seeds).

    python benchmarks/seed_level.py bc+bc-seed1+bc-seed2 \
        wm-switch0.5+wm-switch0.5-seed1+wm-switch0.5-seed2 [--conditions clean,heldout]

Row names are those of benchmarks/ablation.sh ("wm"/"bc" are the shipped study rows).
With 3 seeds against 3 there are 20 splits, so the smallest two-sided p is 0.1.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONDITIONS = ("clean", "push", "heldout", "heldout-push", "intersection")


def row_file(name: str, condition: str) -> Path:
    if name in ("wm", "bc"):
        return ROOT / "benchmarks/results/study" / f"{name}-{condition}.json"
    return ROOT / "benchmarks/results/ablations" / f"{name}-{condition}.json"


def seed_value(name: str, condition: str, metric: str) -> float | None:
    """The metric averaged over the row's drives (None where not evaluated / not defined)."""
    f = row_file(name, condition)
    if not f.is_file():
        return None
    summary = json.loads(f.read_text())["summary"]
    if metric not in summary or summary[metric].get("mean") is None:
        return None
    return float(summary[metric]["mean"])


def permutation_p(a: list[float], b: list[float]) -> float:
    """Two-sided exact permutation p of mean(b) - mean(a) over all relabellings."""
    pooled, k = a + b, len(a)
    observed = abs(statistics.fmean(b) - statistics.fmean(a))
    hits = total = 0
    for idx in itertools.combinations(range(len(pooled)), k):
        ga = [pooled[i] for i in idx]
        gb = [pooled[i] for i in range(len(pooled)) if i not in idx]
        total += 1
        hits += abs(statistics.fmean(gb) - statistics.fmean(ga)) >= observed - 1e-12
    return hits / total


def fmt(values: list[float], scale: float) -> str:
    m = statistics.fmean(values) * scale
    s = statistics.stdev(values) * scale if len(values) > 1 else 0.0
    return f"{m:.1f} ± {s:.1f} ({', '.join(f'{v * scale:.1f}' for v in values)})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("base", help="rows of group A joined by '+', one per training seed")
    ap.add_argument("other", help="rows of group B joined by '+'")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    args = ap.parse_args(argv)
    groups = [args.base.split("+"), args.other.split("+")]
    print(f"| condition | metric | {args.base} (mean ± std over seeds) | {args.other} | B − A | permutation p |")
    print("|---|---|---|---|---|---|")
    for c in args.conditions.split(","):
        if c not in CONDITIONS:
            print(f"seed_level.py: unknown condition {c!r}; known: {', '.join(CONDITIONS)}", file=sys.stderr)
            return 2
        for metric, label in (("driving_score", "driving score"), ("recovery_rate", "recovered %")):
            vals = [[seed_value(n, c, metric) for n in g] for g in groups]
            if any(v is None for g in vals for v in g):
                if metric == "driving_score":
                    missing = [n for g, vs in zip(groups, vals) for n, v in zip(g, vs) if v is None]
                    print(f"| {c} | {label} | not evaluated for {', '.join(missing)} | | | |")
                continue
            a, b = vals
            diff = (statistics.fmean(b) - statistics.fmean(a)) * 100
            print(f"| {c} | {label} | {fmt(a, 100)} | {fmt(b, 100)} | {diff:+.1f} | {permutation_p(a, b):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
