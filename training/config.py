"""Training configuration (pure data: no I/O, no device probing)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

TRAIN_PRESETS: dict[str, dict] = {
    # batch size, learning rate and length per model preset; CLI flags override
    "tiny": {"batch_size": 2, "lr": 1e-3, "steps": 20, "checkpoint_every": 10},
    "small": {"batch_size": 8, "lr": 6e-4, "steps": 3000, "checkpoint_every": 250},
    "paper": {"batch_size": 64, "lr": 1e-4, "steps": 200_000, "checkpoint_every": 2000},
}
TRAIN_PRESETS["tiny-bev"] = TRAIN_PRESETS["tiny"]
TRAIN_PRESETS["small-bev"] = {**TRAIN_PRESETS["small"], "steps": 2000}


@dataclass(frozen=True)
class TrainConfig:
    data: str  # dataset directory written by `wmgen collect`
    out: str  # run directory
    preset: str = "small"  # model preset (wmgen.model.presets)
    mode: str = "wm"  # "wm" (world model) or "bc" (the paper's ablation)
    steps: int | None = None  # optimizer steps; None = the preset's
    batch_size: int | None = None  # episodes per step (per process under DDP); None = the preset's
    lr: float | None = None  # peak learning rate of the 1cycle schedule; None = the preset's
    window: int = 12  # frames per training episode (the paper: 12 at 10 Hz)
    stride: int = 2  # frames between window starts within a drive (overlapping windows)
    weight_decay: float = 0.01
    grad_clip: float = 1.0  # max global gradient norm
    pct_start: float = 0.1  # share of the 1cycle schedule spent warming up
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int | None = None
    keep_checkpoints: int = 2
    loader_workers: int = 0
    device: str = "auto"  # auto = cuda when available
    amp: bool = False  # bfloat16 autocast on CUDA; ignored on CPU
    resume: bool = False
    rerun: str | None = None  # write reconstructions to this .rrd at every checkpoint
    model_overrides: dict = field(default_factory=dict)  # WorldModelConfig fields, e.g. {"switch_prob": 0.3}
    progress: bool = True

    def __post_init__(self) -> None:
        if self.preset not in TRAIN_PRESETS:
            raise ValueError(f"train.preset must be one of {list(TRAIN_PRESETS)}, got {self.preset!r}")
        if self.mode not in ("wm", "bc"):
            raise ValueError(f"train.mode must be 'wm' or 'bc', got {self.mode!r}")
        if self.window < 2:
            raise ValueError(f"train.window must be >= 2 frames, got {self.window}")
        for name in ("steps", "batch_size", "checkpoint_every"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"train.{name} must be >= 1, got {v}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"train.seed must be in [0, 2**32), got {self.seed}")
        if self.lr is not None and not (self.lr > 0 and self.lr < float("inf")):
            raise ValueError(f"train.lr must be a finite number > 0, got {self.lr}")
        if self.loader_workers < 0:
            raise ValueError(f"train.loader_workers must be >= 0, got {self.loader_workers}")
        if not isinstance(self.model_overrides, dict):
            raise ValueError(f"train.model_overrides must be a dict of field overrides, got {self.model_overrides!r}")

    def resolved(self) -> "TrainConfig":
        """Fill the preset's defaults into fields left as None."""
        p = TRAIN_PRESETS[self.preset]
        kw = {k: p[k] for k in ("steps", "batch_size", "lr", "checkpoint_every") if getattr(self, k) is None}
        return type(self)(**{**asdict(self), **kw}) if kw else self

    def to_dict(self) -> dict:
        return asdict(self)

    # fields that may differ between an interrupted run and its resumption (out: a run may be moved)
    RESUME_FREE = ("out", "resume", "progress", "loader_workers", "rerun", "device")
