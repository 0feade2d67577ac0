"""The report's bundle mode: an episode bundle of ``wmgen view``, replayed and shown.

``replayed_episode(ctx)`` replays ``ctx.bundle`` (``wmgen.studio.bundle.replay``: the episode
re-driven or re-loaded, the same warm-up, the logged actions through the viewer's imagination
step) and returns the section ``replay``: the action log (per step its kind, what drove it, the
action that led into it beside what the policy proposed then, the prior's std, KL), the branch points, PSNR and mIoU
against the recording at each step's time (their means over the steps filtered on a real
frame: the warm-up and observed steps), and whether each decoded frame equals the export's (the
bundle's digests; a mismatch is a flag). Media: real | decoded panels of a few steps and a
clip of the whole timeline (imagined steps: a grey real tile).
"""

from __future__ import annotations

import numpy as np

from wmgen.report.sections import _r, _section

SHOWN_STEPS = 6  # panels shown: the last warm-up step and imagined steps spread over the rest


def _grey(shape) -> np.ndarray:
    return np.full(shape, 128, np.uint8)


def _panel(real_rgb, dec_rgb, real_bev, dec_bev, route, size: int) -> np.ndarray:
    """real camera | decoded camera | real BEV | decoded BEV, tiles ``size`` px high; a step
    without a real frame gets grey real tiles."""
    from wmgen.report.media import _tile, bev_rgb, hstack

    real = _grey(dec_rgb.shape) if real_rgb is None else real_rgb
    bev = _grey((*dec_bev.shape, 3)) if real_bev is None else bev_rgb(real_bev, route)
    return hstack([_tile(real, size), _tile(dec_rgb, size), _tile(bev, size), _tile(bev_rgb(dec_bev), size)])


def _shown(steps: int, warmup: int) -> list[int]:
    imagined = list(range(warmup, steps))
    picks = np.rint(np.linspace(0, len(imagined) - 1, num=min(SHOWN_STEPS - 1, len(imagined)))).astype(int)
    return [warmup - 1] + sorted({imagined[k] for k in picks.tolist()}) if imagined else [warmup - 1]


def replayed_episode(ctx) -> tuple[dict, dict]:
    from wmgen.report import core
    from wmgen.report.media import TILE, clip_tile, even
    from wmgen.sim.config import BEV_CLASSES
    from wmgen.sim.disturbance import MAX_STEERING_DEG
    from wmgen.studio import quality
    from wmgen.studio.bundle import replay

    b = ctx.bundle
    rep = replay(b, ctx.model, ctx.decoder, ctx.meta.get("sensors"), label=ctx.choice.label, data=ctx.cfg.data,
                 compare=ctx.compare)
    try:
        st = rep.viewer.state
        ep = st.episode
        log, psnrs, mious = [], [], []
        for i, (r, m) in enumerate(zip(st.steps, rep.matches)):
            real = r.t < ep.frames
            ps = miou = None
            if real:  # imagined steps too: how far imagination is from what really happened then
                ps = quality.psnr(rep.rgb[i], ep.rgb[r.t], max_db=100.0)
                miou = quality.bev_iou(rep.bev[i], ep.bev[r.t], BEV_CLASSES)["miou"]
                if r.kind != "imagined":  # the means: steps the posterior filtered on their real frame
                    psnrs.append(ps)
                    mious.append(miou)
            # the action that led into step i (applied at step i - 1) and what the policy proposed then
            before = st.steps[i - 1] if i else None
            a = None if before is None else before.applied
            pa = None if before is None else before.policy_action
            log.append({
                "step": i, "t": int(r.t), "kind": r.kind, "source": r.source, "real_frame": real,
                "steer_deg": None if a is None else _r(float(a[0]) * MAX_STEERING_DEG + 0.0, 2),
                "accel": None if a is None else _r(float(a[1]) + 0.0, 3),
                "policy_steer_deg": None if pa is None else _r(float(pa[0]) * MAX_STEERING_DEG + 0.0, 2),
                "policy_accel": None if pa is None else _r(float(pa[1]) + 0.0, 3),
                "prior_std": _r(r.prior_std), "kl": _r(r.kl, 3), "psnr_db": _r(ps, 2), "miou": _r(miou, 3),
                "frame_matches": m,
            })
        e = b.episode
        where = f"drive {e.drive} of {e.data}" if e.kind == "recorded" else f"a fresh {e.scenario} drive, seed {e.seed}"
        sec = _section(
            "replay", "Replayed episode: real vs decoded",
            f"The episode bundle {b.where} ({where}, appearance {e.appearance}) is replayed: the episode is "
            f"{'re-loaded' if e.kind == 'recorded' else 're-driven by the expert'}, the posterior warms up on its "
            f"first {b.warmup} real frames and the logged actions are applied through the viewer's imagination "
            "step; every step is decoded and, where the decoder is the bundle's, its frame is compared bit for bit "
            "with the export's (the bundle's digest).",
            bundle=str(b.where), episode=ep.source, exported_utc=b.created_utc, warmup=b.warmup,
            steps=len(st.steps), imagined=b.imagined, observed=b.observed, frames_compared=rep.compared, frames_matched=rep.matched,
            frames_differ=[i for i, m in enumerate(rep.matches) if m is False],
            comparison=("the decoded frames against the bundle's digests" if ctx.compare else
                        f"not compared: the decoder ({ctx.choice.label}) is not the bundle's ({b.decoder.label})"),
            real_steps=len(psnrs), psnr_mean_db=_r(np.mean(psnrs), 2) if psnrs else None,
            miou_mean=_r(np.mean(mious)) if mious else None,
            log=log, branches=[{"at": br.at, "steps": len(br.steps) - 1,
                                "sources": sorted({s.source for s in br.steps[1:]})} for br in b.branches],
        )
        if rep.compared and rep.matched < rep.compared:
            sec["flags"].append(f"{rep.compared - rep.matched} of {rep.compared} decoded frames differ from the "
                                "export's: the world model, decoder or code is not what the bundle was made with")
        ctx.drive_rows.append({"name": f"{e.name} (bundle)", "source": ep.source, "scenario": ep.scenario,
                               "seed": ep.seed, "appearance": ep.appearance, "frames": ep.frames,
                               "heldout_appearance": False})
        images = []
        for i in _shown(len(st.steps), b.warmup):
            r = st.steps[i]
            real = r.t < ep.frames
            panel = _panel(ep.rgb[r.t, 0] if real else None, rep.rgb[i, 0], ep.bev[r.t] if real else None,
                           rep.bev[i], ep.route[r.t] if real else None, TILE)
            images.append({"uri": core.png_data_uri(panel),
                           "caption": f"step {i} (t = {r.t}, {r.kind}, {r.source})"
                                      + ("" if real else ": no real frame (grey)")})
        size = clip_tile(rep.rgb.shape[2], rep.bev.shape[1])
        frames = np.stack([even(_panel(ep.rgb[r.t, 0] if r.t < ep.frames else None, rep.rgb[i, 0],
                                       ep.bev[r.t] if r.t < ep.frames else None, rep.bev[i],
                                       ep.route[r.t] if r.t < ep.frames else None, size))
                           for i, r in enumerate(st.steps)])
        clip = core.clip_item(frames, max(rep.rgb.shape[2], rep.bev.shape[1]),
                              f"the whole timeline, {len(st.steps)} steps at 10 per second: real camera | decoded "
                              "camera | real BEV | decoded BEV (grey: no real frame)")
    finally:
        rep.close()
    return sec, {"images": images, "videos": [clip]}
