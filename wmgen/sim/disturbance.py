"""Steering disturbances: the paper's "30° for 3 frames" pushes, and schedules of them.

A disturbance overrides only the steering of the frames it covers (the
acceleration stays the expert's). Angles are front-wheel angles in degrees,
positive = left; steering action = angle / 45°, the ContinuousAction range (see
``docs/dev/CONTRACTS.md``).

Text form, used by the CLI and ``DriveSpec.disturbances``:
``"ANGLE@START[:DURATION]"`` items separated by commas, e.g.
``"30@50:3,-30@120:3"`` (30° left at frame 50 for 3 frames, then 30° right at 120).
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass

import numpy as np

MAX_STEERING_DEG = 45.0  # |steering action| = 1
_SPEC_FORM = "ANGLE@START[:DURATION], e.g. '30@50:3' or '-30@120'"
_TOKEN = re.compile(r"^\s*([+-]?\d+(?:\.\d*)?)\s*@\s*(\d+)\s*(?::\s*(\d+)\s*)?$")


@dataclass(frozen=True)
class Disturbance:
    """Hold the steering at ``angle_deg`` for frames ``start .. start + duration - 1``."""

    start: int
    duration: int = 3
    angle_deg: float = 30.0

    def __post_init__(self) -> None:
        if int(self.start) != self.start or self.start < 0:
            raise ValueError(f"disturbance start must be an integer frame >= 0, got {self.start!r}")
        if int(self.duration) != self.duration or self.duration < 1:
            raise ValueError(f"disturbance duration must be an integer >= 1 frame, got {self.duration!r}")
        if not np.isfinite(self.angle_deg) or abs(self.angle_deg) > MAX_STEERING_DEG:
            raise ValueError(
                f"disturbance angle_deg must be within ±{MAX_STEERING_DEG:g}° (the steering range), "
                f"got {self.angle_deg!r}"
            )

    @property
    def end(self) -> int:
        """First frame after the disturbance."""
        return self.start + self.duration

    @property
    def steering(self) -> float:
        """The steering action it holds, in [-1, 1]."""
        return float(self.angle_deg) / MAX_STEERING_DEG

    def covers(self, step: int) -> bool:
        return self.start <= step < self.end


def parse_disturbances(spec: str) -> list[Disturbance]:
    """Parse ``"30@50:3,-30@120:3"``; an empty string means no disturbance."""
    if spec is None or not spec.strip():
        return []
    out = []
    for token in spec.split(","):
        m = _TOKEN.match(token)
        if m is None:
            raise ValueError(f"bad disturbance {token.strip()!r} in {spec!r}: expected {_SPEC_FORM}")
        angle, start, duration = float(m.group(1)), int(m.group(2)), m.group(3)
        try:
            out.append(Disturbance(start=start, duration=int(duration) if duration else 3, angle_deg=angle))
        except ValueError as e:
            raise ValueError(f"bad disturbance {token.strip()!r} in {spec!r}: {e}") from None
    return out


class DisturbanceSchedule:
    """Disturbances of one drive; ``apply`` overrides the steering of exactly their frames."""

    def __init__(self, disturbances: list[Disturbance] | tuple[Disturbance, ...] = ()) -> None:
        self.disturbances = sorted(disturbances, key=lambda d: d.start)
        for a, b in zip(self.disturbances, self.disturbances[1:]):
            if b.start < a.end:
                raise ValueError(f"disturbances overlap: {a} and {b}")

    def active(self, step: int) -> Disturbance | None:
        """The disturbance covering frame ``step``, if any."""
        for d in self.disturbances:
            if d.covers(step):
                return d
        return None

    def apply(self, step: int, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """(applied action, whether a disturbance is active) for frame ``step``.

        ``action`` is ``[steering, acceleration]``; it is never modified in place.
        """
        out = np.array(action, dtype=np.float32, copy=True)
        d = self.active(step)
        if d is None:
            return out, False
        out[0] = d.steering
        return out, True

    def to_json(self) -> str:
        """JSON list of ``{start, duration, angle_deg}`` (the drive record's attribute)."""
        return json.dumps([asdict(d) for d in self.disturbances])

    @classmethod
    def from_json(cls, text: str) -> "DisturbanceSchedule":
        items = json.loads(text) if text else []
        if not isinstance(items, list):
            raise ValueError(f"disturbances JSON must be a list of objects, got {text!r}")
        return cls([Disturbance(int(i["start"]), int(i["duration"]), float(i["angle_deg"])) for i in items])

    def __len__(self) -> int:
        return len(self.disturbances)

    def __repr__(self) -> str:
        return f"DisturbanceSchedule({self.disturbances!r})"
