"""``ModelBatch``: the keys, shapes and dtypes of the batch every model call takes.

``EpisodeWindowDataset`` items batched by a DataLoader and
``wmgen.studio.episodes.model_batch`` (B = 1) both give this layout (B episodes,
T frames, NCAM cameras, H×W camera images, Hb×Wb BEV, R range beams):

==============  =========================  ========  ==========================================
key             shape                      dtype     values
==============  =========================  ========  ==========================================
rgb             (B, T, NCAM, 3, H, W)      float32   [0, 1] (uint8 / 255), channels RGB
bev             (B, T, Hb, Wb)             int64     class ids 0..4 = BEV_CLASSES
route           (B, T, 1, Hb, Wb)          float32   {0, 1}, 1 on the ego's route
speed           (B, T, 1)                  float32   m/s, >= 0
action          (B, T, 2)                  float32   expert [steering, acceleration], [-1, 1]:
                                                     the policy's target
applied_action  (B, T, 2)                  float32   the action applied: the expert's, except
                                                     where a disturbance or action noise changed it;
                                                     the posterior conditions on it
ego_motion      (B, T, 6)                  float32   pose of frame t in frame t-1's ego frame:
                                                     dx, dy, dz [m], droll, dpitch, dyaw [rad];
                                                     zero at the drive's first frame
intrinsics      (B, NCAM, 3, 3)            float32   pinhole K [px]
extrinsics      (B, NCAM, 4, 4)            float32   camera-to-ego transform T_E_C [m]
range           (B, T, R)                  float32   optional: range scan [m], beam i at bearing
                                                     2π·i/R counter-clockwise from ego-forward;
                                                     max_range_m = no return
range_rate      (B, T, R)                  float32   optional: radial velocity of each return
                                                     [m/s], + = moving away; 0 = no return
drive_index     (B,)                       int64     optional (dataset items): the drive's index
                                                     in the collection plan
start           (B,)                       int64     optional (dataset items): first frame of the
                                                     window in its drive
==============  =========================  ========  ==========================================

``action`` and ``applied_action`` differ on pushed or noised frames: observing a real
drive takes ``applied_action`` (``applied_actions(batch)``), the policy loss ``action``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypedDict

import torch


class _Frames(TypedDict):
    rgb: torch.Tensor  # (B, T, NCAM, 3, H, W) float32 [0, 1]
    bev: torch.Tensor  # (B, T, Hb, Wb) int64 class ids
    route: torch.Tensor  # (B, T, 1, Hb, Wb) float32 {0, 1}
    speed: torch.Tensor  # (B, T, 1) float32 m/s
    action: torch.Tensor  # (B, T, 2) float32: the expert's label
    applied_action: torch.Tensor  # (B, T, 2) float32: what the drive executed
    ego_motion: torch.Tensor  # (B, T, 6) float32
    intrinsics: torch.Tensor  # (B, NCAM, 3, 3) float32
    extrinsics: torch.Tensor  # (B, NCAM, 4, 4) float32


class ModelBatch(_Frames, total=False):
    """A model batch (the table in the module docstring); the keys of ``_Frames`` are required."""

    range: torch.Tensor  # (B, T, R) float32 m: datasets with a range sensor
    range_rate: torch.Tensor  # (B, T, R) float32 m/s
    drive_index: torch.Tensor  # (B,) int64: dataset items
    start: torch.Tensor  # (B,) int64: dataset items


def applied_actions(batch: Mapping) -> torch.Tensor:
    """The actions a real drive executed, (B, T, 2): what the posterior observes them with.

    Raises KeyError when the batch has none: its ``action`` (the expert's label) is no
    substitute, it differs on pushed or noised frames.
    """
    try:
        return batch["applied_action"]
    except KeyError:
        raise KeyError(
            f"the batch has no 'applied_action' (keys: {', '.join(sorted(batch))}); observing a drive needs the "
            "actions it executed, not the expert's labels 'action': build batches with "
            "wmgen.data.dataset.EpisodeWindowDataset or wmgen.studio.episodes.model_batch"
        ) from None
