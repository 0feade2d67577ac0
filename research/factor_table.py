"""One table of the covariate-shift study's ablations: every factor of the method it ablates.

Each row is one training setting of the world model, trained by `research/ablation.sh train`
(or shipped) and driven under the study's conditions by `research/ablation.sh eval`; its
cells are the driving score averaged over the setting's training seeds (each seed first
averaged over its 24 drives), with the difference to the shipped world model's seeds in
brackets. The reference rows (expert, BC, shipped WM) come first.

    python research/factor_table.py [--out research/results/study_factors.md]

Seed-level tests of any two rows: `research/seed_level.py A+B C+D`; paired over drives:
`research/ablation.sh compare A+B C+D`. A row whose results files are missing is listed as
not evaluated, so the table can be printed while runs are still being driven.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import statistics
import sys
from pathlib import Path

from wmgen.fileio import atomic_write_text

ROOT = Path(__file__).resolve().parent.parent

_spec = importlib.util.spec_from_file_location("seed_level", ROOT / "research" / "seed_level.py")
seed_level = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(seed_level)

CONDITIONS = ("clean", "push", "heldout", "heldout-push")
SHIPPED_WM = "wm+kl01h0-seed1+kl01h0-seed2"
BC = "bc+bc-seed1+bc-seed2"

# (factor, setting, rows joined by '+': one per training seed). Settings differ from the shipped
# world model only where named (checkpoints/README.md has the shipped command).
FACTORS: tuple[tuple[str, str, str], ...] = (
    ("reference", "behaviour cloning (shipped BC)", BC),
    ("reference", "world model (shipped WM: KL 0.1, p = 0.15, free nats 1 representation / 0 dynamics, 12 frames, 256 drives)", SHIPPED_WM),
    ("switching probability", "p = 0 (never continue from the prior)", "wm-switch0+wm-switch0-seed1"),
    ("switching probability", "p = 0.5", "wm-switch0.5+wm-switch0.5-seed1+wm-switch0.5-seed2"),
    ("switching probability", "p = 1 (the prior after the first frame)", "wm-switch1"),
    ("KL weight", "KL × 1, in the representation too", "wm-kl1"),
    ("KL weight", "KL × 0.01, in the representation too", "wm-kl001"),
    ("KL weight", "KL × 0.001, in the representation too", "klw001"),
    ("free nats", "16 free nats per step on the dynamics KL (shipped: 0)", "wm-fn16+wm-fn16-seed1"),
    ("horizon", "24-frame episodes, 4 per step (same frames per step)", "wm-h24+wm-h24-seed1"),
    ("data size", "128 drives", "wm-data128"),
    ("data size", "512 drives", "wm-data512+wm-data512-seed1"),
    ("model size", "4 scene queries, o/s/H/GRU 256 wide (3.1 M parameters, shipped 2.0 M)", "wm-wide"),
    ("beyond them: recoveries in the data", "every training drive pushed, the expert's corrections as labels: BC", "push-bc"),
    ("beyond them: recoveries in the data", "the same data: world model, prior on the applied action", "push-wm-applied"),
    ("beyond them: the RGB weight", "RGB × 30 with the decoder's layout options: BC", "recon-rgb30-bc+recon-rgb30-bc-seed1"),
    ("beyond them: the RGB weight", "the same: world model", "recon-rgb30-wm+recon-rgb30-wm-seed1"),
)


# every row's file is read once, however many cells (and differences) use it
_seed_values = functools.lru_cache(maxsize=None)(seed_level.seed_values)


def seed_means(rows: str, condition: str, metric: str = "driving_score") -> list[float] | None:
    """The metric of each training seed's row (in percent), or None if any row lacks the condition."""
    values = [_seed_values(name, condition) for name in rows.split("+")]
    if any(v is None or metric not in v for v in values):
        return None
    return [v[metric] * 100 for v in values]


def cell(rows: str, condition: str, baseline: str | None = SHIPPED_WM) -> str:
    """Seed mean, its difference to ``baseline``'s (none for the baseline itself or None), and
    after pushes the share recovered."""
    vals = seed_means(rows, condition)
    if vals is None:
        return "not evaluated"
    text = f"{statistics.fmean(vals):.1f}"
    if baseline is not None and rows != baseline:
        base = seed_means(baseline, condition)
        if base is not None:
            text += f" ({statistics.fmean(vals) - statistics.fmean(base):+.1f})"
    if condition.endswith("push"):
        rec = seed_means(rows, condition, "recovery_rate")
        if rec is not None:
            text += f", {statistics.fmean(rec):.0f} %"
    return text


def expert_cell(condition: str) -> str:
    """The expert reads the simulator state, so its held-out-appearance cells are its training ones."""
    return cell("expert", condition.removeprefix("heldout").lstrip("-") or "clean", baseline=None)


def table() -> str:
    lines = [
        "| factor | setting | seeds | clean | pushes (recovered) | held-out appearance | held-out + pushes (recovered) |",
        "|---|---|---|---|---|---|---|",
        "| reference | expert (privileged state) | – | " + " | ".join(expert_cell(c) for c in CONDITIONS) + " |",
    ]
    for factor, setting, rows in FACTORS:
        cells = " | ".join(cell(rows, c) for c in CONDITIONS)
        lines.append(f"| {factor} | {setting} | {len(rows.split('+'))} | {cells} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    text = table()
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
