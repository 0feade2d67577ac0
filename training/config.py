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

# the policy stage's defaults, whatever the preset: only the policy learns, from longer windows
# (histories closer to a closed-loop drive's), with a lower rate
POLICY_STAGE = {"batch_size": 4, "lr": 3e-4, "steps": 1500, "checkpoint_every": 250, "window": 24}
STAGES = ("joint", "policy")


@dataclass(frozen=True)
class TrainConfig:
    data: str  # dataset directory written by `wmgen collect`
    out: str  # run directory
    preset: str = "small"  # model preset (wmgen.model.presets)
    mode: str = "wm"  # "wm" (world model) or "bc" (the paper's ablation)
    steps: int | None = None  # optimizer steps; None = the preset's
    batch_size: int | None = None  # episodes per step (per process under DDP); None = the preset's
    lr: float | None = None  # peak learning rate of the 1cycle schedule; None = the preset's
    window: int | None = None  # frames per training episode; None = 12 (the paper: 12 at 10 Hz), policy stage 24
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
    # "joint": the whole model (the paper); "policy": only the policy, on the frozen model in
    # ``init`` (its encoder, posterior, history, prior and decoders unchanged)
    stage: str = "joint"
    init: str | None = None  # the world-model folder the policy stage starts from
    fresh_policy: bool = True  # policy stage: a newly initialised policy, not the one in ``init``

    def __post_init__(self) -> None:
        if self.preset not in TRAIN_PRESETS:
            raise ValueError(f"train.preset must be one of {list(TRAIN_PRESETS)}, got {self.preset!r}")
        if self.mode not in ("wm", "bc"):
            raise ValueError(f"train.mode must be 'wm' or 'bc', got {self.mode!r}")
        if self.stage not in STAGES:
            raise ValueError(f"train.stage must be one of {list(STAGES)}, got {self.stage!r}")
        if self.stage == "policy" and not self.init:
            raise ValueError("train.stage 'policy' trains the policy of a trained model: give train.init "
                             "(--init RUN, a run, step or save_pretrained folder)")
        if self.stage == "joint" and self.init:
            raise ValueError("train.init is read by the policy stage only: give --stage policy, or drop --init")
        if self.window is not None and self.window < 2:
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
        p = POLICY_STAGE if self.stage == "policy" else {**TRAIN_PRESETS[self.preset], "window": 12}
        kw = {k: p[k] for k in ("steps", "batch_size", "lr", "checkpoint_every", "window") if getattr(self, k) is None}
        return type(self)(**{**asdict(self), **kw}) if kw else self

    def to_dict(self) -> dict:
        return asdict(self)

    # fields that may differ between an interrupted run and its resumption (out: a run may be moved)
    RESUME_FREE = ("out", "resume", "progress", "loader_workers", "rerun", "device")
