"""Training-seed-level comparison of two groups of study rows.

`wmgen compare --paired` bootstraps over the 24 evaluation drives: its interval holds the
drives' noise, not the training seed's. This script treats each training seed as one
sample: per seed, the driving score (and recovery) averaged over its drives; per group,
the mean and standard deviation over seeds; between groups, the difference of means and
an exact permutation test over the seed labels (all splits of the pooled seeds).

    python research/seed_level.py bc+bc-seed1+bc-seed2 \
        wm-switch0.5+wm-switch0.5-seed1+wm-switch0.5-seed2 [--conditions clean,heldout]

Row names are those of research/ablation.sh ("wm"/"bc" are the shipped study rows).
With 3 seeds against 3 there are 20 splits, so the smallest two-sided p is 0.1.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from pathlib import Path

from wmgen.eval.table import load_results

ROOT = Path(__file__).resolve().parent.parent
CONDITIONS = ("clean", "push", "heldout", "heldout-push", "intersection", "traffic")
METRICS = (("driving_score", "driving score"), ("recovery_rate", "recovered %"))


def row_file(name: str, condition: str) -> Path:
    """The results file of row NAME under CONDITION, where research/ablation.sh writes it
    ("expert", "wm", "bc": the vector study's rows; "grid-wm", "grid-bc": the shipped grid pair's)."""
    if name in ("expert", "wm", "bc"):
        return ROOT / "benchmarks/results/study" / f"{name}-{condition}.json"
    if name in ("grid-wm", "grid-bc"):
        return ROOT / "benchmarks/results/study-grid" / f"{name.removeprefix('grid-')}-{condition}.json"
    return ROOT / "research/results/ablations" / f"{name}-{condition}.json"


def seed_values(name: str, condition: str) -> dict[str, float] | None:
    """Each metric of METRICS averaged over the row's drives (absent where not defined, e.g.
    recovery without pushes); None where the row was not evaluated under the condition."""
    f = row_file(name, condition)
    if not f.is_file():
        return None
    summary = load_results(f)["summary"]
    return {m: float(summary[m]["mean"]) for m, _ in METRICS if summary.get(m, {}).get("mean") is not None}


def permutation_p(a: list[float], b: list[float]) -> float:
    """Two-sided exact permutation p of mean(b) - mean(a) over all relabellings."""
    pooled, k, n = a + b, len(a), len(a) + len(b)
    total = sum(pooled)
    observed = abs(statistics.fmean(b) - statistics.fmean(a))
    diffs = [abs((total - sum(ga)) / (n - k) - sum(ga) / k) for ga in itertools.combinations(pooled, k)]
    return sum(d >= observed - 1e-12 for d in diffs) / len(diffs)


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
        rows = [[seed_values(n, c) for n in g] for g in groups]
        missing = [n for g, vs in zip(groups, rows, strict=True) for n, v in zip(g, vs, strict=True) if v is None]
        if missing:
            print(f"| {c} | {METRICS[0][1]} | not evaluated for {', '.join(missing)} | | | |")
            continue
        for metric, label in METRICS:
            if any(metric not in v for g in rows for v in g):
                continue
            a, b = ([v[metric] for v in g] for g in rows)
            diff = (statistics.fmean(b) - statistics.fmean(a)) * 100
            print(f"| {c} | {label} | {fmt(a, 100)} | {fmt(b, 100)} | {diff:+.1f} | {permutation_p(a, b):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
