"""Markdown tables of evaluation results, shaped like the paper's Table II (one column per
agent: expert, BC, world model), and ``wmgen compare`` over several results files.

``paired_difference`` compares two agents drive by drive. Every eval drives the same
plan (scenario, seed, appearance) for a given config, so the drives pair up. That
removes the variance between drives, which dominates the mean ± std over seed groups.
The table gives the mean difference, a 95 % bootstrap interval over the paired drives,
and how many drives each agent did better on.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ROWS = [
    # (label, summary key, scale, format)
    ("Driving score ↑", "driving_score", 100.0, "{:.1f}"),
    ("Route completion % ↑", "route_completion", 100.0, "{:.1f}"),
    ("Infraction penalty ↑", "infraction_penalty", 100.0, "{:.1f}"),
    ("Route completed, no crash % ↑", "completed_without_crash", 100.0, "{:.1f}"),
    ("Crash rate % ↓", "crashed", 100.0, "{:.1f}"),
    ("Off-road rate % ↓", "off_road", 100.0, "{:.1f}"),
    ("Recovered after push % ↑", "recovery_rate", 100.0, "{:.1f}"),
    ("Time to recover s ↓", "time_to_recover_s", 1.0, "{:.2f}"),
    ("Peak deviation after push m ↓", "peak_deviation_m", 1.0, "{:.2f}"),
    ("Mean speed m/s", "mean_speed", 1.0, "{:.1f}"),
    ("Jerk m/s³ ↓", "jerk", 1.0, "{:.1f}"),
    ("Min time-to-collision s ↑", "min_ttc_s", 1.0, "{:.1f}"),
    ("Reward ↑", "reward", 1.0, "{:.1f}"),
    ("Policy step ms", "latency_ms", 1.0, "{:.2f}"),
]


class ResultsFileError(ValueError):
    """A results file that is not JSON or not of ``wmgen eval``'s shape (bad data: the CLI exits 1)."""

    exit_code = 1


def load_results(path: str | Path) -> dict:
    """A ``wmgen eval`` results file, its shape checked (``ResultsFileError`` naming the field)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: results file not found (write one with `wmgen eval --out`)") from None
    except json.JSONDecodeError as e:
        raise ResultsFileError(f"{path}: not JSON ({e})") from e
    if not isinstance(data, dict) or data.get("format") != "wmgen-eval-v1":
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ResultsFileError(f"{path}: not a wmgen eval results file (format {found!r}); write one with "
                               "`wmgen eval --out`")
    for key, kind in RESULTS_FIELDS.items():
        if not isinstance(data.get(key), kind):
            raise ResultsFileError(f"{path}: field {key!r} is missing or not a {kind.__name__}: the file is damaged "
                                   "or was edited; write it again with `wmgen eval --out`")
    if not isinstance(data["agent"].get("kind"), str):
        raise ResultsFileError(f"{path}: field 'agent.kind' is missing: the file is damaged; write it again with "
                               "`wmgen eval --out`")
    return data


RESULTS_FIELDS = {"config": dict, "agent": dict, "summary": dict, "drives": list}
"""The fields every reader of a results file uses, and their JSON types."""


def _plan_difference(a: dict, b: dict) -> str | None:
    """The first config field that makes two evals' drive plans differ, as ``'f' (x vs y)``; None if equal."""
    for f in PAIRING_FIELDS:
        if a["config"].get(f) != b["config"].get(f):
            return f"{f!r} ({a['config'].get(f)!r} vs {b['config'].get(f)!r})"
    return None


def pool_training_seeds(results: list[dict], paths: list[str] | None = None) -> dict:
    """One results dict from several evals of the same plan by models of different training seeds.

    Each drive's numbers are the mean over the files (a crash rate becomes the share of seeds
    that crashed there); its pushes are all the files' pushes, so recovery pools them. The
    summary is recomputed over the pooled drives. Raises ValueError, naming the file and the
    field, unless every file drove the same plan."""
    from wmgen.eval.runner import SUMMARY_METRICS, summarise, summarise_per_scenario

    base = results[0]
    names = paths or [f"results #{i + 1}" for i in range(len(results))]
    for r, name in zip(results[1:], names[1:], strict=True):
        if (diff := _plan_difference(r, base)) is not None:
            raise ValueError(f"{name}: cannot pool with {names[0]}: config field {diff} differs")
    keyed = [{_drive_key(d): d for d in r["drives"]} for r in results]
    drives = []
    for key, d0 in keyed[0].items():
        ds = [k.get(key) for k in keyed]
        if any(d is None for d in ds):
            missing = names[[d is None for d in ds].index(True)]
            raise ValueError(f"{missing}: has no drive {key} that {names[0]} has; pool evals of the same plan")
        pooled = dict(d0)
        for k in SUMMARY_METRICS:  # every per-drive number the summary reads
            vals = [float(d[k]) for d in ds if d.get(k) is not None]
            pooled[k] = float(np.mean(vals)) if vals else None
        pooled["pushes"] = [p for d in ds for p in d["pushes"]]
        drives.append(pooled)
    groups = base["config"]["seeds"]
    return {**base, "agent": dict(base["agent"], pooled_from=names), "drives": drives,
            "summary": summarise(drives, groups),
            "per_scenario": summarise_per_scenario(drives, base["config"]["scenarios"], groups)}


def label(result: dict) -> str:
    kind = result["agent"]["kind"]
    return {"expert": "Expert", "bc": "Behaviour cloning", "wm": "World model"}.get(kind, kind)


def _cell(summary: dict, key: str, scale: float, fmt: str) -> str:
    s = summary.get(key)
    if not s or s.get("mean") is None:
        return "–"
    return f"{fmt.format(s['mean'] * scale)} ± {fmt.format(s['std'] * scale)}"


def comparison_table(results: list[dict], names: list[str] | None = None) -> str:
    names = names or [label(r) for r in results]
    lines = ["| Metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(results)]
    for title, key, scale, fmt in ROWS:
        if not any(key in r["summary"] for r in results):
            continue
        lines.append(f"| {title} | " + " | ".join(_cell(r["summary"], key, scale, fmt) for r in results) + " |")
    cfg = results[0]["config"]
    lines.append("")
    lines.append(
        f"{cfg['seeds']} seed groups × {len(cfg['scenarios'])} scenarios ({', '.join(cfg['scenarios'])}) × "
        f"{cfg['episodes']} drives of {cfg['steps'] / 10:.0f} s; appearance: {cfg['appearance']}; "
        f"disturbances: {cfg['disturb'] or 'none'}; mean ± std over seed groups."
    )
    return "\n".join(lines)


# (label, per-drive key, scale, format, higher is better)
PAIRED_ROWS = [
    ("Driving score", "driving_score", 100.0, "{:+.1f}", True),
    ("Route completion %", "route_completion", 100.0, "{:+.1f}", True),
    ("Crash rate %", "crashed", 100.0, "{:+.1f}", False),
    ("Off-road rate %", "off_road", 100.0, "{:+.1f}", False),
    ("Recovered after push %", "recovery_rate", 100.0, "{:+.1f}", True),
]
PAIRING_FIELDS = ("scenarios", "seeds", "episodes", "steps", "appearance", "disturb")


def _drive_key(d: dict) -> tuple:
    return (d["scenario"], d["seed"], d["appearance"])


def _drive_value(d: dict, key: str) -> float | None:
    if key == "recovery_rate":
        return float(np.mean([p["recovered"] for p in d["pushes"]])) if d["pushes"] else None
    v = d.get(key)
    return None if v is None else float(v)


def paired_difference(base: dict, other: dict, key: str, n_boot: int = 10_000, seed: int = 0) -> dict:
    """``other − base`` for one per-drive metric over the drives both results share.

    Returns the mean difference, its 95 % percentile-bootstrap interval (drives resampled
    with replacement, ``seed`` fixed so the table is reproducible), the number of pairs,
    and how many pairs ``other`` is above / level with / below ``base`` on. Drives where
    either value is missing (no push reached, say) are left out.
    """
    if (diff := _plan_difference(base, other)) is not None:
        raise ValueError(f"cannot pair drives: the results differ in config field {diff}; run both evals "
                         "with the same --scenarios/--seeds/--episodes/--steps/--appearance/--disturb")
    b = {_drive_key(d): _drive_value(d, key) for d in base["drives"]}
    pairs = [(b[k], v) for d in other["drives"] if (k := _drive_key(d)) in b
             and b[k] is not None and (v := _drive_value(d, key)) is not None]
    if not pairs:
        return {"mean": None, "lo": None, "hi": None, "n": 0, "above": 0, "level": 0, "below": 0}
    diff = np.array([o - a for a, o in pairs])
    rng = np.random.default_rng(seed)
    boot = diff[rng.integers(0, len(diff), size=(n_boot, len(diff)))].mean(1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"mean": float(diff.mean()), "lo": float(lo), "hi": float(hi), "n": len(diff),
            "above": int((diff > 1e-9).sum()), "level": int((np.abs(diff) <= 1e-9).sum()),
            "below": int((diff < -1e-9).sum())}


def paired_table(results: list[dict], names: list[str] | None = None) -> str:
    """Each results file after the first against the first, drive by drive."""
    names = names or [label(r) for r in results]
    base, others = results[0], results[1:]
    title = (f"Paired by drive against {names[0]} (difference, 95 % bootstrap interval; "
             "drives better / level / worse):")
    lines = [title, "",
             "| Metric | " + " | ".join(names[1:]) + " |", "|---|" + "---|" * len(others)]
    for row, key, scale, fmt, higher in PAIRED_ROWS:
        cells = []
        for r in others:
            p = paired_difference(base, r, key)
            if p["n"] == 0:
                cells.append("–")
                continue
            better, worse = (p["above"], p["below"]) if higher else (p["below"], p["above"])
            cells.append(f"{fmt.format(p['mean'] * scale)} [{fmt.format(p['lo'] * scale)}, "
                         f"{fmt.format(p['hi'] * scale)}]; {better}/{p['level']}/{worse} of {p['n']}")
        if any(c != "–" for c in cells):
            lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
