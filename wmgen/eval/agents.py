"""Drivers for closed-loop evaluation: the privileged expert, and a trained checkpoint
driving from its own sensors (encoder → history → posterior → policy; no privileged
state, the prior is not run).

An agent is used as: ``reset(world)``, then per frame ``act(world, scene, obs)`` → the
action it wants, and ``applied(action)`` with what was really executed (a disturbance
may have overridden the steering), which the model feeds back as a_{t-1}.
"""

from __future__ import annotations

import numpy as np


class ExpertAgent:
    name = "expert"
    needs_sensors = False

    def __init__(self) -> None:
        self._expert = None

    def reset(self, world) -> None:
        from wmgen.sim.expert import PrivilegedExpert

        self._expert = PrivilegedExpert(world)
        self._expert.reset()

    def act(self, world, scene, obs) -> np.ndarray:
        return np.asarray(self._expert.act(), dtype=np.float32)

    def applied(self, action: np.ndarray) -> None:
        pass


class ModelAgent:
    """A world-model (or BC) checkpoint driving from rendered sensors."""

    needs_sensors = True

    def __init__(self, checkpoint: str) -> None:
        import torch

        from wmgen.model.pretrained import load_world_model
        from wmgen.sim.config import SensorConfig

        self.torch = torch
        self.model, self.meta = load_world_model(checkpoint)
        if not self.meta.get("sensors"):
            raise ValueError(f"{checkpoint}: the checkpoint records no sensor config; retrain it with this wmgen")
        self.sensors = SensorConfig.from_dict(self.meta["sensors"])
        self.name = self.meta["config"]["mode"]
        self.intrinsics = self.extrinsics = None

    def reset(self, world) -> None:
        self.state = self.model.initial(1)
        self.prev_rgb = None
        self.prev_pose = None

    def _tensor(self, x, dtype=None):
        return self.torch.as_tensor(np.ascontiguousarray(x), dtype=dtype or self.torch.float32)

    def act(self, world, scene, obs) -> np.ndarray:
        from wmgen.sim.drive import relative_motion

        torch = self.torch
        rgb = self._tensor(obs["rgb"]).permute(0, 3, 1, 2)[None] / 255.0  # (1, NCAM, 3, H, W)
        pose = np.asarray(world.ego_pose, dtype=np.float64)
        motion = np.zeros(6, np.float32) if self.prev_pose is None else relative_motion(self.prev_pose, pose)
        if self.intrinsics is None:
            self.intrinsics = self._tensor(obs["intrinsics"])[None]
            self.extrinsics = self._tensor(obs["extrinsics"])[None]
        action, self.state = self.model.act(
            self.state, rgb, self.prev_rgb if self.prev_rgb is not None else rgb,
            self._tensor(obs["route"])[None, None], torch.tensor([[scene.speed]], dtype=torch.float32),
            self._tensor(motion)[None], self.intrinsics, self.extrinsics,
            range_scan=self._tensor(obs["range"])[None] if "range" in obs else None,
            range_rate=self._tensor(obs["range_rate"])[None] if "range_rate" in obs else None,
        )
        self.prev_rgb, self.prev_pose = rgb, pose
        return action[0].numpy().astype(np.float32)

    def applied(self, action: np.ndarray) -> None:
        # the posterior conditions on the action actually executed at t-1 (a*_{t-1} in training)
        self.state.action = self._tensor(action)[None]
