"""Markdown tables of evaluation results, shaped like the paper's Table II (one column per
agent: expert, BC, world model), and ``wmgen compare`` over several results files."""

from __future__ import annotations

import json
from pathlib import Path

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


def load_results(path: str | Path) -> dict:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: results file not found (write one with `wmgen eval --out`)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from e
    if data.get("format") != "wmgen-eval-v1":
        raise ValueError(f"{path}: not a wmgen eval results file (format {data.get('format')!r})")
    return data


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
