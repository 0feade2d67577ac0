"""Counterfactual pushes in imagination beside the same pushes in the simulator, and
predicted collisions in imagined futures.

Imagination: the posterior warms up on the first ``warmup`` real frames of a held-out
drive; the prior then rolls ``horizon`` steps forward under a push (``core.PUSH_SCRIPTS``:
30° left or right for 3 steps, full braking for 6, or none) followed by the policy; every
imagined latent is decoded and the decoded BEV is read with ``analysis.lane_pose`` (lateral
offset and heading in the lane) and ``analysis.collision_overlap`` (vehicle pixels in the
ego footprint). Offsets are measured from the lane the ego was in at the push (the real BEV
of the frame imagination starts from), and recovery is read only for the steering pushes:
"hold" and "brake" have no push to recover from.

Reality: the checkpoint's own policy drives the same scenario and seed closed-loop with the
eval runner's ``run_drive``, the same push applied at frame ``warmup``; the runner's
recovery metric (back within 0.5 m / 5° of a lane centre within 5 s, no crash) is reported;
every crash, off-road and unrecovered push there is a closed-loop safety failure of its own.
"""

from __future__ import annotations

import numpy as np

from wmgen.eval.metrics import DT, RECOVER_HEADING_DEG, RECOVER_LATERAL_M, RECOVER_WINDOW
from wmgen.report import analysis
from wmgen.report.sections import _r, _section, _unavailable

PUSHES = ("hold", "left", "right", "brake")
STEERING = ("left", "right")  # the pushes a recovery is read for; "hold" and "brake" do not steer the car away
REAL_DISTURB = {"left": "30@{t}:3", "right": "-30@{t}:3"}
BRAKE_FRAMES = 6
# how a simulated drive ended (wmgen.eval.runner's end reasons), as the flags word it
ENDS = {"steps": "drove to the end of the drive", "collision": "crashed", "off_road": "left the road",
        "blocked": "stopped on a clear road", "destination": "reached its destination"}
PUSH_EFFECT_MIN = 0.01  # a push changing fewer decoded BEV pixels than this (vs. no push) is flagged


class _BrakingAgent:
    """Wraps a closed-loop agent: full braking (acceleration -1) for ``frames`` frames
    from ``start``, steering the agent's own (the disturbance module overrides steering only)."""

    needs_sensors = True

    def __init__(self, inner, start: int, frames: int) -> None:
        self.inner, self.start, self.frames, self.t = inner, start, frames, 0
        self.name = inner.name

    def reset(self, world) -> None:
        self.inner.reset(world)
        self.t = 0

    def act(self, world, scene, obs) -> np.ndarray:
        a = np.array(self.inner.act(world, scene, obs), dtype=np.float32)
        if self.start <= self.t < self.start + self.frames:
            a[1] = -1.0
        self.t += 1
        return a

    def applied(self, action) -> None:
        self.inner.applied(action)


def _state_after(view, t: int, model):
    """The latent state after real frame t of a filtered drive (what imagination starts from)."""
    from wmgen.model.world_model import LatentState

    r = view.rollout
    if t + 1 >= r.states.shape[1]:
        return r.final
    speed = None if r.speeds is None else r.speeds[:, t]
    route = None if r.routes is None else r.routes[:, t]
    return LatentState(model.history_step(r.histories[:, t], r.states[:, t], r.actions[:, t]), r.states[:, t],
                       r.actions[:, t], speed, route=route)


def _imagine(ctx, view, t: int, push: str) -> dict:
    """One imagined rollout from after real frame t under ``push``: decoded frames + readings."""
    from wmgen.report import core
    from wmgen.report.media import to_uint8_images

    rollout = core.imagine(ctx.model, _state_after(view, t, ctx.model), ctx.cfg.horizon, core.PUSH_SCRIPTS[push])
    dec = core.decode_latents(ctx.decoder, rollout.latents, reference=core.reference_frame(view.ep.rgb[0]))
    bev = dec.bev[0].numpy()  # (H, Hb, Wb)
    footprint = analysis.ego_footprint(view.ep.bev[t])
    overlap = [analysis.collision_overlap(b, footprint) for b in bev]
    return {
        "rgb": to_uint8_images(dec.rgb[0, :, 0].numpy()), "bev": bev,
        "overlap": overlap, "collided": [o >= analysis.COLLISION_OVERLAP for o in overlap],
        "actions": rollout.actions[0].numpy(),
    }


def _real_drive(ctx, agent, view, push: str) -> dict:
    from wmgen.eval.runner import run_drive

    cfg = ctx.cfg
    entry = {"group": 0, "scenario": view.ep.scenario, "seed": int(view.ep.seed), "appearance": view.ep.appearance}
    if push == "brake":
        d = run_drive(_BrakingAgent(agent, cfg.warmup, BRAKE_FRAMES), entry, cfg.real_steps, "", agent.sensors)
    else:
        disturb = REAL_DISTURB[push].format(t=cfg.warmup) if push in REAL_DISTURB else ""
        d = run_drive(agent, entry, cfg.real_steps, disturb, agent.sensors)
    out = {"frames": d["frames"], "end": d["end"], "crashed": bool(d["crashed"]), "off_road": bool(d["off_road"]),
           "pushed": push in STEERING, "recovered": None, "peak_deviation_m": None, "steps_to_recover": None}
    if d["pushes"]:  # only steering pushes are disturbances of the runner; hold and brake have none
        p = d["pushes"][0]
        out.update(recovered=bool(p["recovered"]), peak_deviation_m=_r(p["peak_deviation_m"], 3),
                   steps_to_recover=p["steps_to_recover"])
    return out


def _outcome(real: dict) -> str:
    """What the policy did in the simulator, for a flag: 'the policy left the road'."""
    if real["pushed"] and not (real["crashed"] or real["off_road"]):
        return "the policy " + ("recovered" if real["recovered"]
                                else f"did not recover within {RECOVER_WINDOW * DT:g} s")
    return "the policy " + ENDS.get(real["end"], real["end"])


def _safety_failures(name: str, push: str, real: dict, warmup: int) -> list[dict]:
    """The simulator drive's closed-loop safety failure, if any (``sections._section``'s
    ``safety``): a crash, leaving the road, or a steering push not recovered from."""
    last = real["frames"] - 1  # the frame the drive ended on (10 Hz)
    after = f"{(last - warmup) / 10:.1f} s after the push" if real["pushed"] and last >= warmup else \
        f"at {last / 10:.1f} s" + (f", before the push at {warmup / 10:.1f} s" if real["pushed"] else "")
    dev = (f" (peak deviation {real['peak_deviation_m']:.1f} m from its lane at the push)"
           if real["peak_deviation_m"] is not None else "")
    what = f"{name}, {'push ' + push if real['pushed'] else push}: in the simulator the policy"
    if real["crashed"]:
        return [{"kind": "crash", "text": f"{what} crashed {after}{dev}"}]
    if real["off_road"]:
        return [{"kind": "off_road", "text": f"{what} left the road {after}{dev}"}]
    if real["recovered"] is False:
        return [{"kind": "no_recovery", "text": f"{what} did not get back within {RECOVER_LATERAL_M:g} m and "
                 f"{RECOVER_HEADING_DEG:g}° of a lane centre within {RECOVER_WINDOW * DT:g} s{dev}"}]
    return []


def _clip(im: dict, push_steps: int) -> np.ndarray:
    from wmgen.report.media import clip_tile, even, imagined_panel

    size = clip_tile(im["rgb"].shape[1], im["bev"].shape[1])
    return np.stack([even(imagined_panel(im["rgb"][k], im["bev"][k], k < push_steps or im["collided"][k], size))
                     for k in range(len(im["rgb"]))])


def _native(im: dict) -> int:
    """The sensor's own height in pixels of a clip's tiles (the larger of camera and BEV)."""
    return max(im["rgb"].shape[1], im["bev"].shape[1])


def counterfactuals(ctx) -> tuple[dict, dict]:
    from wmgen.eval.agents import ModelAgent
    from wmgen.report import core, plots

    cfg = ctx.cfg
    method = (f"From the latent state after {cfg.warmup} real frames the prior imagines {cfg.horizon} steps under "
              "each push (30° left/right for 3 steps, full braking for 6, or none) and the policy after it; "
              "recovery in imagination = the decoded BEV puts the ego back within "
              f"{RECOVER_LATERAL_M:g} m (+ half a BEV pixel) and {RECOVER_HEADING_DEG:g}° of the centre of the lane "
              "it was in at the push with no predicted collision (read for the left and right pushes only: hold "
              "and brake have no push to recover from), "
              + analysis.LANE_METHOD + " The simulator column drives the same scenario and seed with this "
              f"checkpoint's policy and the same push at frame {cfg.warmup} (wmgen eval's recovery rule; its peak "
              "deviation is from the lane the ego was in at the push); a push that changes almost no decoded BEV "
              "pixel against no push is flagged.")
    title = "Counterfactuals: pushes in imagination and in the simulator"
    if not ctx.has_prior:
        return _unavailable("counterfactuals", title, method,
                            f"This is a behaviour-cloning (mode {ctx.model.cfg.mode!r}) checkpoint: it has no prior, "
                            "so it cannot imagine; only the closed-loop section shows how it reacts to pushes.")
    # the raster quantises the lane centre to half a pixel: widen the lateral limit by that much
    lat_limit = RECOVER_LATERAL_M + 0.5 * ctx.sensors.bev.resolution
    sec = _section("counterfactuals", title, method, thresholds={
        "recover_lateral_m": lat_limit, "recover_heading_deg": RECOVER_HEADING_DEG,
        "collision_overlap": analysis.COLLISION_OVERLAP, "push_effect_min": PUSH_EFFECT_MIN})
    agent = ModelAgent(cfg.checkpoint)
    res, ego_row = ctx.sensors.bev.resolution, ctx.sensors.bev.ego_row
    seen, rows, videos, curves, imagined = set(), [], [], {}, []
    for v in ctx.train_views:
        if v.ep.scenario in seen or v.ep.seed is None:
            continue  # one drive per scenario
        seen.add(v.ep.scenario)
        t = cfg.warmup - 1  # every push starts after real frame t: one start lane for all
        hold = None
        for push in PUSHES:  # "hold" first: the other pushes are compared with it
            im = _imagine(ctx, v, t, push)
            hold = hold or im
            imagined.append((f"{v.name} / {push}", v, t, im))
            start_pose, lane, poses = analysis.offsets_from_push_lane(v.ep.bev[t], im["bev"], res, ego_row)
            rec = analysis.recovery_in_imagination(poses, im["collided"],
                                                   core.PUSH_STEPS[push] if push in STEERING else None,
                                                   lat_limit, RECOVER_HEADING_DEG)
            # how much the push changes the imagined future at all (vs. no push)
            rec["bev_changed"] = _r(float((im["bev"] != hold["bev"]).mean()), 4)
            rec["rgb_changed"] = _r(float(np.abs(im["rgb"].astype(np.int16) - hold["rgb"]).mean()), 3)
            real = _real_drive(ctx, agent, v, push)
            row = {"drive": v.name, "push": push, "imagined": rec, "real": real,
                   "lateral_m": [_r(p.lateral_m, 3) if p else None for p in poses],
                   "heading_deg": [_r(p.heading_deg, 2) if p else None for p in poses],
                   "start_lane_real_bev": None if lane is None else
                   {"lateral_m": _r(start_pose.lateral_m, 3), "heading_deg": _r(start_pose.heading_deg, 2),
                    "edge": (None if lane.edge is None else ("left", "right")[lane.edge]),
                    "centre_from_edge_m": None if lane.edge is None else _r(lane.centre_from_edge_m, 3)}}
            rows.append(row)
            sec["safety"] += _safety_failures(v.name, push, real, cfg.warmup)
            curves[f"{v.ep.scenario} {push}"] = np.array([np.nan if x is None else x for x in row["lateral_m"]])
            videos.append(core.clip_item(_clip(im, core.PUSH_STEPS[push]), _native(im),
                                         f"{v.name}: imagined, push {push} (red frame: push active or collision "
                                         "predicted); decoded camera | decoded BEV"))
            ignored = push != "hold" and rec["bev_changed"] < PUSH_EFFECT_MIN
            if ignored:
                # nothing moved, so "recovered" would only mean "never left the lane in imagination"
                rec.update(recovered=None, steps_to_recover=None, ignored_push=True)
                sec["flags"].append(f"{v.name}, push {push}: imagination ignores the push "
                                    f"({100 * rec['bev_changed']:.2f} % of decoded BEV pixels differ from no push; "
                                    f"in the simulator {_outcome(real)})")
            elif push in STEERING and rec["recovered"] is False:
                sec["flags"].append(f"{v.name}, push {push}: no recovery in imagination")
            elif push in STEERING and rec["recovered"] is None:
                sec["flags"].append(f"{v.name}, push {push}: recovery unknown — the start lane is not placed in "
                                    "any decoded BEV after the push")
            if rec["recovered"] and (real["crashed"] or real["recovered"] is False):
                sec["flags"].append(f"{v.name}, push {push}: imagination recovers but the simulator does not "
                                    f"({_outcome(real)}) — the model is over-confident here")
    ctx.imagined = imagined
    pushed = [r for r in rows if r["push"] in STEERING]
    sec["rows"] = rows
    sec["pushes_total"] = len(pushed)
    sec["imagined_recovered"] = sum(bool(r["imagined"]["recovered"]) for r in pushed)
    sec["real_recovered"] = sum(bool(r["real"]["recovered"]) for r in pushed)
    plot = plots.line_plot(curves, "imagined step (0.1 s)", "lateral offset [m]",
                           "Imagined lateral offset from the lane at the push (decoded BEV)",
                           hline=(lat_limit, f"±{lat_limit:g} m"), symmetric=True)
    return sec, {"videos": videos, "plots": [{"uri": plot, "caption": "lateral offset from the lane at the push, "
                                                                      "per imagined step"}]}


def collisions(ctx) -> tuple[dict, dict]:
    from wmgen.report import core
    from wmgen.report.media import even, imagined_panel

    cfg = ctx.cfg
    method = ("Every imagined future (the counterfactuals above, plus the policy imagined from every "
              f"{cfg.collision_stride}th real frame of each drive) is decoded, and a collision is predicted at the "
              f"first step where at least {100 * analysis.COLLISION_OVERLAP:.0f} % of the ego's footprint (its box "
              "in the real BEV raster) is decoded as class vehicle (unreliable when the decoder does so already for the "
              "real start frame).")
    title = "Predicted collisions in imagined futures"
    if not ctx.has_prior:
        return _unavailable("collisions", title, method,
                            f"This is a behaviour-cloning (mode {ctx.model.cfg.mode!r}) checkpoint: it has no prior, "
                            "so it imagines no futures to check for collisions.")
    imagined = list(ctx.imagined)
    for v in ctx.train_views:
        for t in range(cfg.warmup - 1, v.ep.frames - 1, cfg.collision_stride):
            imagined.append((f"{v.name} / policy from frame {t}", v, t, _imagine(ctx, v, t, "hold")))
    sec = _section("collisions", title, method, thresholds={"collision_overlap": analysis.COLLISION_OVERLAP},
                   rollouts=len(imagined))
    events, images = [], []
    for name, v, t, im in imagined:
        k = next((i for i, c in enumerate(im["collided"]) if c), None)
        if k is None:
            continue
        # a decoder that paints a vehicle over the ego even when reconstructing the real start
        # frame says nothing about the future: such events are kept but marked unreliable
        base = analysis.collision_overlap(v.dec_bev[t], analysis.ego_footprint(v.ep.bev[t]))
        reliable = base < analysis.COLLISION_OVERLAP
        events.append({"rollout": name, "start_frame": int(t), "step": int(k), "time_s": _r(0.1 * (k + 1), 2),
                       "overlap": _r(im["overlap"][k], 3), "start_overlap": _r(base, 3), "reliable": reliable})
        what = "collision predicted" if reliable else "collision decoded (unreliable: the decoder also puts a " \
            f"vehicle on the ego in the real start frame, {100 * base:.0f} %)"
        sec["flags"].append(f"{name}: {what} {0.1 * (k + 1):.1f} s ahead "
                            f"({100 * im['overlap'][k]:.0f} % of the ego footprint is a vehicle)")
        ks = sorted({max(0, k - 2), k})
        strip = np.concatenate([even(imagined_panel(im["rgb"][i], im["bev"][i], marker=i == k)) for i in ks], axis=0)
        images.append({"uri": core.png_data_uri(strip),
                       "caption": f"{name}: imagined steps {', '.join(map(str, ks))} (red: predicted collision)"})
    sec["events"] = events
    sec["predicted"] = sum(e["reliable"] for e in events)
    sec["unreliable"] = len(events) - sec["predicted"]
    return sec, {"images": images}
