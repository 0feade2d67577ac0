"""Open-loop diagnostics of a checkpoint's policy on recorded drives (docs/results.md, "Why").

For random batches of 12-frame windows of a dataset (the training sampler's draws at steps
far beyond any run's length), with the posterior means (``observe(sample=False)``):

* action L1 against the expert, per dimension (steering, acceleration);
* input sensitivity: how far the action moves when the policy's s_t (or H_{t-1}) is swapped
  between random frames of the batch, the other input kept — a policy that ignores its
  latent barely moves;
* the posterior's mean std, the spread of its means across frames, and the prior's std;
* (wm) how far the prior's mean moves when its action input a_{t-1} (the expert's, here) or its
  history H_{t-1} is swapped between random frames — a prior that ignores the action cannot
  imagine a push, and its KL cannot teach the policy anything through a_{t-1};
* (wm) an imagined push (``WorldModel.imagine_push``, the ``loss.recover_weight`` term's rollout):
  from a random frame the frozen world model imagines the policy's drive after a 30° push held
  3 frames, and the same drive without it (same start, noise and sign). Reported: the KL to the
  demonstration's posterior per imagined frame, pushed and unpushed, and the counter-steer —
  how far the policy's steering after the push moves against it relative to the unpushed
  drive (action units; > 0 = it steers back in imagination);
* with ``--grad-sources``: for each term of the training loss (a training-mode forward, as
  ``wmgen train`` does it), the norm of its gradient in each module — which term shapes which
  part of the network.

    python research/diagnose_policy.py --data data/small256 checkpoints/small-bc checkpoints/small-wm

Writes ``research/results/policy_diagnostics.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from wmgen.training.checkpoint import load_model
from wmgen.training.loop import StepSampler

from wmgen.data.dataset import EpisodeWindowDataset
from wmgen.fileio import atomic_write_json


def diagnose(checkpoint: str, dataset: EpisodeWindowDataset, batches: int, batch_size: int) -> dict:
    model, meta = load_model(checkpoint)
    model.eval()
    sampler = StepSampler(len(dataset), batch_size, 10**9, 0, 0, 0, 1)
    swap = torch.Generator().manual_seed(0)
    l1, swap_s, swap_h, post_std, spread, prior_std = [], [], [], [], [], []
    prior_swap_a, prior_swap_h = [], []
    kl_pushed, kl_unpushed, counter = [], [], []
    for k in range(batches):
        idx = sampler.indices(10**6 + k)
        items = [dataset[i] for i in idx]
        b = {key: torch.stack([it[key] for it in items]) for key in items[0]}
        with torch.no_grad():
            r = model.observe(model.encode(b), b["action"], sample=False)
            s, h = r.states.flatten(0, 1), r.histories.flatten(0, 1)  # (B*T, S), (B*T, Hd)
            a = model.policy(s, h)
            perm = torch.randperm(s.shape[0], generator=swap)
            l1.append((a - b["action"].flatten(0, 1)).abs().mean(0))
            swap_s.append((model.policy(s[perm], h) - a).abs().mean(0))
            swap_h.append((model.policy(s, h[perm]) - a).abs().mean(0))
            post_std.append(r.posterior.std.mean())
            spread.append(r.posterior.mean.std((0, 1)).mean())
            if r.prior is not None:
                prior_std.append(r.prior.std.mean())
                # the action the prior at t saw: a_{t-1} (zero before the first frame)
                a_prev = torch.cat([torch.zeros_like(b["action"][:, :1]), b["action"][:, :-1]], 1).flatten(0, 1)
                base = model.rssm.prior(h, a_prev).mean
                prior_swap_a.append((model.rssm.prior(h, a_prev[perm]).mean - base).abs().mean())
                prior_swap_h.append((model.rssm.prior(h[perm], a_prev).mean - base).abs().mean())
                kp, ap, sign = model.imagine_push(r, torch.Generator().manual_seed(k))
                k0, a0, _ = model.imagine_push(r, torch.Generator().manual_seed(k), push=0.0)
                after = model.cfg.loss.recover_push_frames
                kl_pushed.append(kp.mean(0))
                kl_unpushed.append(k0.mean(0))
                counter.append((-sign * (ap[:, after:, 0] - a0[:, after:, 0])).mean())

    def pair(xs):
        m = torch.stack(xs).mean(0).tolist()
        return {"steering": m[0], "acceleration": m[1]}

    return {
        "checkpoint": checkpoint,
        "mode": meta["config"]["mode"],
        "windows": batches * batch_size,
        "action_l1": pair(l1),
        "action_change_when_s_swapped": pair(swap_s),
        "action_change_when_h_swapped": pair(swap_h),
        "posterior_std": float(torch.stack(post_std).mean()),
        "posterior_mean_spread": float(torch.stack(spread).mean()),
        "prior_std": float(torch.stack(prior_std).mean()) if prior_std else None,
        "prior_change_when_action_swapped": float(torch.stack(prior_swap_a).mean()) if prior_swap_a else None,
        "prior_change_when_h_swapped": float(torch.stack(prior_swap_h).mean()) if prior_swap_h else None,
        "imagined_push": None if not kl_pushed else {
            "kl_pushed_per_frame": torch.stack(kl_pushed).mean(0).tolist(),
            "kl_unpushed_per_frame": torch.stack(kl_unpushed).mean(0).tolist(),
            "counter_steer": float(torch.stack(counter).mean()),
        },
    }


MODULES = {
    "encoder": lambda m: m.encoder, "posterior": lambda m: m.rssm.posterior_head,
    "prior": lambda m: m.rssm.prior_head, "gru": lambda m: m.rssm.gru, "policy": lambda m: m.policy,
    "decoder": lambda m: m.decoder,
}


def gradient_sources(checkpoint: str, dataset: EpisodeWindowDataset, batches: int, batch_size: int) -> dict:
    """{loss term: {module: mean gradient norm}} over ``batches`` training-mode batches."""
    model, _ = load_model(checkpoint)
    model.train()
    sampler = StepSampler(len(dataset), batch_size, 10**9, 0, 0, 0, 1)
    sums: dict[str, dict[str, float]] = {}
    for k in range(batches):
        items = [dataset[i] for i in sampler.indices(2 * 10**6 + k)]
        b = {key: torch.stack([it[key] for it in items]) for key in items[0]}
        _, terms = model.loss(b, torch.Generator().manual_seed(k))
        names = [n for n, t in terms.items() if t.requires_grad]
        for n in names:
            model.zero_grad()
            terms[n].backward(retain_graph=n != names[-1])
            row = sums.setdefault(n, {})
            for mod, get in MODULES.items():
                g = [p.grad for p in get(model).parameters() if p.grad is not None]
                norm = float(torch.sqrt(sum((x.double() ** 2).sum() for x in g))) if g else 0.0
                row[mod] = row.get(mod, 0.0) + norm / batches
    return sums


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="run or step folders written by `wmgen train`")
    p.add_argument("--data", required=True, help="dataset directory (e.g. the training data)")
    p.add_argument("--batches", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--grad-sources", action="store_true",
                   help="also measure each loss term's gradient norm per module (training-mode forward)")
    p.add_argument("--out", default="research/results/policy_diagnostics.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    np.random.seed(0)
    dataset = EpisodeWindowDataset(args.data, window=12, stride=2)
    results = [diagnose(c, dataset, args.batches, args.batch_size) for c in args.checkpoints]
    if args.grad_sources:
        for r in results:
            r["gradient_norms"] = gradient_sources(r["checkpoint"], dataset, min(args.batches, 4), args.batch_size)
            print(f"{r['checkpoint']}: gradient norm of each loss term in each module")
            print("  " + " " * 8 + "".join(f"{m:>11s}" for m in MODULES))
            for term, row in r["gradient_norms"].items():
                print(f"  {term:8s}" + "".join(f"{row[m]:11.4f}" for m in MODULES))
    for r in results:
        print(
            f"{r['checkpoint']} ({r['mode']}): L1 steer {r['action_l1']['steering']:.3f} "
            f"accel {r['action_l1']['acceleration']:.3f}; swap s -> "
            f"{r['action_change_when_s_swapped']['steering']:.4f}/{r['action_change_when_s_swapped']['acceleration']:.4f}, "
            f"swap H -> {r['action_change_when_h_swapped']['steering']:.4f}/"
            f"{r['action_change_when_h_swapped']['acceleration']:.4f}; posterior std {r['posterior_std']:.3f}, "
            f"spread of means {r['posterior_mean_spread']:.3f}"
            + (f"; prior mean moves {r['prior_change_when_action_swapped']:.4f} when a_t-1 is swapped, "
               f"{r['prior_change_when_h_swapped']:.4f} when H_t-1 is" if r["prior_std"] is not None else "")
        )
        if r["imagined_push"]:
            ip = r["imagined_push"]
            print(f"  imagined push: KL to the demonstration {np.mean(ip['kl_pushed_per_frame']):.2f} nats/frame "
                  f"(unpushed {np.mean(ip['kl_unpushed_per_frame']):.2f}); counter-steer {ip['counter_steer']:+.4f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, {"data": args.data, "results": results})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
