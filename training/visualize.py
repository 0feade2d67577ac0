"""Rerun recordings of training: real vs reconstructed camera and BEV at each checkpoint.

Entities ``train/real/rgb``, ``train/decoded/rgb``, ``train/real/bev``,
``train/decoded/bev`` for the first episode of a batch, on two timelines: ``step``
(the optimizer step) and ``frame`` (time within the episode).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from wmgen.data.batch import ModelBatch, applied_actions


class ReconstructionLogger:
    def __init__(self, rrd_path: str) -> None:
        import rerun as rr

        self.rr = rr
        Path(rrd_path).parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("wmgen_training")
        self.rec.save(str(rrd_path))

    @torch.no_grad()
    def log(self, model, batch: ModelBatch, step: int) -> None:
        from wmgen.data.rerun_log import colourise_bev

        rr, rec = self.rr, self.rec
        was_training = model.training
        model.eval()
        one = {k: v[:1] if torch.is_tensor(v) else v for k, v in batch.items()}
        rollout = model.observe(model.encode(one), applied_actions(one), sample=False)  # what the drive executed
        out = model.decode(rollout)
        model.train(was_training)
        real = (one["rgb"][0, :, 0].permute(0, 2, 3, 1).cpu().numpy() * 255).astype(np.uint8)  # (T, H, W, 3)
        fake = (out.rgb[0, :, 0].permute(0, 2, 3, 1).cpu().numpy() * 255).astype(np.uint8)
        bev_real = colourise_bev(one["bev"][0].cpu().numpy())
        bev_fake = colourise_bev(out.bev[0].cpu().numpy())
        rec.set_time("step", sequence=step)
        for t in range(real.shape[0]):
            rec.set_time("frame", sequence=t)
            rec.log("train/real/rgb", rr.Image(real[t]))
            rec.log("train/decoded/rgb", rr.Image(fake[t]))
            rec.log("train/real/bev", rr.Image(bev_real[t]))
            rec.log("train/decoded/bev", rr.Image(bev_fake[t]))
        rec.flush()

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
