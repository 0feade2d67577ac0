"""World-model modules: shapes, the GRU's form, the KL path to the policy, BC ablation, overfitting."""

from __future__ import annotations

import pytest
import torch

from wmgen.model.encoder import EncoderConfig
from wmgen.model.policy import PolicyConfig
from wmgen.model.rssm import DreamerGRU, Gaussian, RSSMConfig, gaussian_kl
from wmgen.model.vit import DinoV2ViT, ViTConfig
from wmgen.model.world_model import WorldModel, WorldModelConfig

B, T, IMG, BEV = 2, 4, 32, 32


def tiny_config(mode: str = "wm", **kw) -> WorldModelConfig:
    return WorldModelConfig(
        encoder=EncoderConfig(vit=ViTConfig(image_size=IMG, patch_size=8, dim=32, depth=1, heads=2),
                              dim=32, heads=8, blocks=4, obs_dim=32, route_grid=8),
        rssm=RSSMConfig(state_dim=16, history_dim=32, hidden_dim=32, action_embed_dim=8),
        policy=PolicyConfig(hidden_dim=32),
        decoder_config={"style_dim": 32, "base_channels": 32, "min_channels": 16},
        mode=mode, image_size=IMG, bev_size=BEV, **kw,
    )


def fake_batch(seed: int = 0, ncam: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    from wmgen.sim.config import CameraConfig

    cam = CameraConfig(width=IMG, height=IMG)
    return {
        "rgb": torch.rand(B, T, ncam, 3, IMG, IMG, generator=g),
        "route": (torch.rand(B, T, 1, BEV, BEV, generator=g) > 0.8).float(),
        "speed": torch.rand(B, T, 1, generator=g) * 30,
        "action": torch.rand(B, T, 2, generator=g) * 2 - 1,
        "ego_motion": torch.randn(B, T, 6, generator=g),
        "bev": torch.randint(0, 5, (B, T, BEV, BEV), generator=g),
        "intrinsics": torch.tensor(cam.intrinsics(), dtype=torch.float32).expand(B, ncam, 3, 3),
        "extrinsics": torch.tensor(cam.extrinsics(), dtype=torch.float32).expand(B, ncam, 4, 4),
    }


def test_vit_shapes_and_position_interpolation():
    vit = DinoV2ViT(ViTConfig(image_size=32, patch_size=8, dim=32, depth=2, heads=2))
    assert vit(torch.rand(3, 3, 32, 32)).shape == (3, 1 + 16, 32)
    # another input size reuses the stored grid, resized
    assert vit(torch.rand(1, 3, 48, 64)).shape == (1, 1 + 6 * 8, 32)
    with pytest.raises(ValueError, match="patch size"):
        vit(torch.rand(1, 3, 30, 32))


def test_dreamer_gru_form():
    gru = DreamerGRU(4, 6)
    assert gru.linear.bias is None  # one fused bias-free linear
    assert gru.linear.out_features == 3 * 6 and gru.norm.normalized_shape == (18,)
    # with zero pre-activations the update gate is sigmoid(-1): the state mostly persists
    torch.nn.init.zeros_(gru.linear.weight)
    h = torch.ones(2, 6)
    out = gru(torch.zeros(2, 4), h)
    expected = (1 - torch.sigmoid(torch.tensor(-1.0))) * h  # candidate tanh(0.5·0) = 0
    assert torch.allclose(out, expected, atol=1e-6)


def test_gaussian_kl_matches_closed_form():
    q = Gaussian(torch.tensor([[0.5, -1.0]]), torch.tensor([[0.5, 2.0]]))
    p = Gaussian(torch.zeros(1, 2), torch.ones(1, 2))
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(q.mean, q.std), torch.distributions.Normal(p.mean, p.std)
    ).sum(-1)
    assert torch.allclose(gaussian_kl(q, p), ref, atol=1e-6)


@pytest.mark.parametrize("ncam", [1, 2])
def test_world_model_shapes(ncam):
    torch.manual_seed(0)
    model = WorldModel(tiny_config(num_cameras=ncam))
    batch = fake_batch(ncam=ncam)
    obs = model.encode(batch)
    assert obs.shape == (B, T, 32)
    roll = model.observe(obs, batch["action"])
    assert roll.states.shape == (B, T, 16) and roll.histories.shape == (B, T, 32)
    assert roll.actions.shape == (B, T, 2) and roll.actions.abs().max() <= 1
    assert roll.prior.mean.shape == (B, T, 16) and roll.posterior.std.min() > 0
    out = model.decode(roll)
    assert out.rgb.shape == (B, T, ncam, 3, IMG, IMG) and out.bev.shape == (B, T, BEV, BEV)
    imagined = model.imagine(roll.final, horizon=5)
    assert imagined.states.shape == (B, 5, 16) and imagined.posterior is None
    total, terms = model.loss(batch)
    assert set(terms) >= {"rgb", "bev", "action", "kl", "kl_raw"} and torch.isfinite(total)


def test_scene_queries_read_several_tokens_into_one_observation():
    from dataclasses import replace

    base = tiny_config()
    torch.manual_seed(0)
    one = WorldModel(base)
    assert one.encoder.scene_query.shape == (1, 1, 32)  # the shipped layout: one query
    assert one.encoder.scene_out[1].in_features == 32
    torch.manual_seed(0)
    four = WorldModel(replace(base, encoder=replace(base.encoder, scene_queries=4)))
    assert four.encoder.scene_query.shape == (1, 4, 32) and four.encoder.scene_out[1].in_features == 128
    batch = fake_batch()
    obs = four.encode(batch)
    assert obs.shape == (B, T, 32) and torch.isfinite(obs).all()
    # every query's token reaches o_t: each one's gradient is non-zero
    obs.square().sum().backward()
    assert (four.encoder.scene_query.grad.abs().sum(-1) > 0).all()
    with pytest.raises(ValueError, match="scene_queries"):
        EncoderConfig(scene_queries=0)


def _policy_grad_from_kl(mode: str, **loss) -> float:
    from wmgen.model.world_model import LossConfig

    torch.manual_seed(0)
    model = WorldModel(tiny_config(mode=mode, switch_prob=0.0, loss=LossConfig(**loss)))
    _, terms = model.loss(fake_batch())
    if "kl" not in terms:
        return 0.0
    model.zero_grad()
    terms["kl"].backward()
    return sum(p.grad.abs().sum().item() for p in model.policy.parameters() if p.grad is not None)


def test_kl_gradient_reaches_policy_only_in_wm_mode():
    assert _policy_grad_from_kl("wm") > 0.0
    assert _policy_grad_from_kl("bc") == 0.0


def test_policy_kl_grad_scales_the_kl_gradient_into_the_policy():
    full = _policy_grad_from_kl("wm")
    assert _policy_grad_from_kl("wm", policy_kl_grad=0.0) == 0.0
    # the forward pass is unchanged, so the gradient is exactly scaled (up to float rounding)
    assert abs(_policy_grad_from_kl("wm", policy_kl_grad=0.25) - 0.25 * full) < 1e-4 * full
    with pytest.raises(ValueError, match="policy_kl_grad"):
        _policy_grad_from_kl("wm", policy_kl_grad=1.5)


def test_history_kl_grad_cuts_the_kl_gradient_into_the_representation_only():
    from wmgen.model.world_model import LossConfig

    def grads(**loss):
        torch.manual_seed(0)
        model = WorldModel(tiny_config(switch_prob=0.0, loss=LossConfig(kl_rep=0.0, **loss)))
        _, terms = model.loss(fake_batch())
        model.zero_grad()
        terms["kl"].backward()
        norm = lambda m: sum(p.grad.abs().sum().item() for p in m.parameters() if p.grad is not None)
        return norm(model.rssm.gru) + norm(model.encoder), norm(model.policy), norm(model.rssm.prior_head)

    rep, pol, prior = grads()
    rep0, pol0, prior0 = grads(history_kl_grad=0.0)
    # only the path through a_{t-1} and the policy's inputs is left ...
    assert rep > 0 and 0 < rep0 < 0.05 * rep
    assert grads(history_kl_grad=0.0, policy_kl_grad=0.0)[0] == 0.0  # ... and it is the only one
    assert pol0 == pytest.approx(pol, rel=1e-5) and pol > 0  # the policy's, through a_{t-1}, is kept
    assert prior0 == pytest.approx(prior, rel=1e-5)  # the prior trains as before
    with pytest.raises(ValueError, match="history_kl_grad"):
        grads(history_kl_grad=-0.5)


def test_frozen_prior_passes_gradient_to_its_inputs_only():
    from wmgen.model.rssm import RSSM

    torch.manual_seed(0)
    rssm = RSSM(RSSMConfig(state_dim=4, history_dim=6, hidden_dim=8, action_embed_dim=3), obs_dim=5)
    h, a = torch.randn(2, 6, requires_grad=True), torch.randn(2, 2, requires_grad=True)
    p, pf = rssm.prior(h, a), rssm.prior(h, a, frozen=True)
    assert torch.equal(p.mean, pf.mean) and torch.equal(p.std, pf.std)
    (pf.mean.sum() + pf.std.sum()).backward()
    assert all(q.grad is None for q in rssm.parameters())
    assert h.grad.abs().sum() > 0 and a.grad.abs().sum() > 0


def test_frozen_history_passes_gradient_to_its_inputs_only():
    from wmgen.model.rssm import RSSM

    torch.manual_seed(0)
    rssm = RSSM(RSSMConfig(state_dim=4, history_dim=6, hidden_dim=8, action_embed_dim=3, action_in_gru=True), obs_dim=5)
    h, s, a = (torch.randn(2, n, requires_grad=True) for n in (6, 4, 2))
    out, frozen = rssm.history(h, s, a), rssm.history(h, s, a, frozen=True)
    assert torch.equal(out, frozen)
    frozen.sum().backward()
    assert all(q.grad is None for q in rssm.parameters())
    assert all(x.grad.abs().sum() > 0 for x in (h, s, a))


def _recover_grads(**loss) -> tuple[dict, dict[str, float]]:
    from wmgen.model.world_model import LossConfig

    torch.manual_seed(0)
    model = WorldModel(tiny_config(switch_prob=0.0, loss=LossConfig(**loss)))
    _, terms = model.loss(fake_batch(), generator=torch.Generator().manual_seed(0))
    if "recover" in terms:
        model.zero_grad()
        terms["recover"].backward()
    norm = lambda m: sum(p.grad.abs().sum().item() for p in m.parameters() if p.grad is not None)
    parts = {"policy": model.policy, "prior": model.rssm.prior_head, "gru": model.rssm.gru,
             "posterior": model.rssm.posterior_head, "encoder": model.encoder, "decoder": model.decoder}
    return terms, {k: norm(m) for k, m in parts.items()}


def test_imagined_push_loss_trains_the_policy_alone():
    """loss.recover_weight: the frozen world model imagines the policy's drive after a push;
    the KL to the demonstration's posterior reaches the policy and nothing else."""
    terms, _ = _recover_grads()
    assert "recover" not in terms  # off by default: the paper's loss
    terms, grads = _recover_grads(recover_weight=1.0, recover_horizon=2)
    assert terms["recover"].item() > 0
    assert grads["policy"] > 0
    assert all(v == 0.0 for k, v in grads.items() if k != "policy"), grads


def test_imagined_push_holds_the_steering_and_compares_the_following_frames():
    from wmgen.model.world_model import LossConfig

    torch.manual_seed(0)
    model = WorldModel(tiny_config(switch_prob=0.0, loss=LossConfig(recover_weight=1.0, recover_horizon=5)))
    batch = fake_batch()
    rollout = model.observe(model.encode(batch), batch["action"], generator=torch.Generator().manual_seed(0))
    fed = []  # the actions the imagined drive followed, as the prior saw them
    prior = model.rssm.prior
    model.rssm.prior = lambda h, a, frozen=False: fed.append(a.detach()) or prior(h, a, frozen=frozen)
    kl, actions, sign = model.imagine_push(rollout, torch.Generator().manual_seed(1))
    model.rssm.prior = prior
    # a horizon longer than the episode is cut to the T - 1 frames after its first
    assert kl.shape == (B, T - 1) and (kl > 0).all() and actions.shape == (B, T - 1, 2)
    assert torch.equal(torch.stack(fed, 1), actions.detach())
    pushed = actions[:, : model.cfg.loss.recover_push_frames, 0]
    assert torch.allclose(pushed, (sign * 30 / 45).expand_as(pushed))  # the push held the steering
    assert set(sign.flatten().tolist()) <= {-1.0, 1.0}
    # without the push the imagined drive differs, from the same t0 and signs
    kl0, actions0, sign0 = model.imagine_push(rollout, torch.Generator().manual_seed(1), push=0.0)
    assert torch.equal(sign0, sign) and (actions0[:, : model.cfg.loss.recover_push_frames, 0] == 0).all()
    assert not torch.allclose(kl, kl0)
    # a shorter horizon fits wherever t0 falls
    short = WorldModel(tiny_config(switch_prob=0.0, loss=LossConfig(recover_weight=1.0, recover_horizon=2)))
    for seed in range(8):
        assert short.imagine_push(rollout, torch.Generator().manual_seed(seed))[0].shape == (B, 2)
    for bad in ({"recover_weight": -1.0}, {"recover_horizon": 0}, {"recover_push": 1.5}):
        with pytest.raises(ValueError, match="recover"):
            LossConfig(**bad)


def test_kl_applied_trains_the_prior_on_the_applied_actions_alone():
    """With kl_applied the prior's weights learn from what happened (the applied a_t-1), not from
    the policy's action: their gradient no longer depends on the policy; the policy still gets the KL's."""
    from wmgen.model.world_model import LossConfig

    def grads(policy_seed: int, **loss):
        torch.manual_seed(0)
        model = WorldModel(tiny_config(switch_prob=0.0, loss=LossConfig(**loss)))
        torch.manual_seed(policy_seed)
        for q in model.policy.parameters():
            torch.nn.init.normal_(q, std=0.3)
        batch = fake_batch()
        batch["applied_action"] = batch["action"].flip(1)  # a disturbance changed what was applied
        _, terms = model.loss(batch, generator=torch.Generator().manual_seed(0))
        model.zero_grad()
        terms["kl"].backward()
        prior = torch.cat([q.grad.flatten() for q in model.rssm.prior_head.parameters()])
        pol = sum(q.grad.abs().sum().item() for q in model.policy.parameters() if q.grad is not None)
        return prior, pol

    # the paper's form: the prior is fed the policy's action, so another policy changes its gradient
    a, _ = grads(1)
    b, _ = grads(2)
    assert not torch.allclose(a, b)
    a, pol_a = grads(1, kl_applied=1.0)
    b, _ = grads(2, kl_applied=1.0)
    assert torch.allclose(a, b, atol=1e-7) and a.abs().sum() > 0 and pol_a > 0
    with pytest.raises(ValueError, match="kl_applied"):
        LossConfig(kl_applied=-1.0)


def test_posterior_reads_the_applied_action():
    from wmgen.model.world_model import LossConfig

    torch.manual_seed(0)
    model = WorldModel(tiny_config(mode="bc", loss=LossConfig()))
    batch = fake_batch()
    _, clean = model.loss(batch)
    batch["applied_action"] = batch["action"].clone()
    assert torch.equal(model.loss(batch)[1]["action"], clean["action"])
    batch["applied_action"][:, :, 0] = 1.0  # steering pushed on every frame
    _, pushed = model.loss(batch)
    assert not torch.equal(pushed["action"], clean["action"])  # the posterior, and so the policy, saw it


def test_bc_mode_is_deterministic_and_has_no_kl():
    torch.manual_seed(0)
    model = WorldModel(tiny_config(mode="bc"))
    batch = fake_batch()
    l1, t1 = model.loss(batch)
    l2, _ = model.loss(batch)
    assert "kl" not in t1 and torch.equal(l1, l2)


def test_tiny_model_overfits_one_batch():
    torch.manual_seed(0)
    model = WorldModel(tiny_config())
    batch = fake_batch()  # random pixels and labels: only memorisation lowers the loss
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    history = []
    for step in range(60):
        total, terms = model.loss(batch, generator=g)
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append({k: float(v) for k, v in terms.items()} | {"total": float(total)})
    first, last = history[0], history[-1]
    assert last["rgb"] < 0.3 * first["rgb"], (first, last)
    assert last["action"] < 0.8 * first["action"], (first, last)
    assert last["total"] < 0.7 * first["total"], (first, last)


def test_presets_and_dotted_overrides():
    from wmgen.model.presets import MODEL_PRESETS, model_preset
    from wmgen.sim.config import SENSOR_PRESETS

    for name in MODEL_PRESETS:  # each model preset fits its own sensor preset (tiny-bev: tiny's)
        sensors = SENSOR_PRESETS[name.removesuffix("-bev")]
        cfg = model_preset(name, sensors)
        assert cfg.image_size == sensors.cameras[0].width
        assert cfg.bev_size == sensors.bev.size
    cfg = model_preset("tiny", **{"switch_prob": 0.3, "rssm.state_dim": 8, "decoder_config.style_dim": 8})
    assert cfg.switch_prob == 0.3 and cfg.rssm.state_dim == 8 and cfg.decoder_config["style_dim"] == 8
    assert cfg.decoder_config["base_channels"] == 32  # the rest of the dict is kept
    # fields that are checked against each other can be given in any order
    cfg = model_preset("tiny", **{"rssm.init_std": 0.05, "rssm.min_std": 0.01})
    assert (cfg.rssm.init_std, cfg.rssm.min_std) == (0.05, 0.01)
    with pytest.raises(ValueError, match="unknown model config field 'nope'"):
        model_preset("tiny", **{"rssm.nope": 1})
    with pytest.raises(ValueError, match="patch size"):
        model_preset("small", SENSOR_PRESETS["tiny"].__class__(
            cameras=(SENSOR_PRESETS["tiny"].cameras[0].__class__(width=36, height=36),)))


def test_decode_frames_subsamples_the_reconstruction():
    from dataclasses import replace

    from wmgen.model.world_model import LossConfig

    torch.manual_seed(0)
    model = WorldModel(replace(tiny_config(), loss=LossConfig(decode_frames=2)))
    seen = []
    original = model.decoder.loss
    model.decoder.loss = lambda z, rgb, bev: (seen.append(z.shape[1]), original(z, rgb, bev))[1]
    total, _ = model.loss(fake_batch())
    assert seen == [2] and torch.isfinite(total)


def test_rssm_init_std_sets_both_heads_sigma_at_initialisation():
    from wmgen.model.rssm import RSSM, RSSMConfig

    torch.manual_seed(0)
    rssm = RSSM(RSSMConfig(state_dim=8, history_dim=16, hidden_dim=16, action_embed_dim=4,
                           min_std=0.01, init_std=0.1), obs_dim=12)
    h, a = torch.zeros(3, 16), torch.zeros(3, 2)
    # the last layer's weights still add input-dependent spread; the bias centres σ on init_std
    for g in (rssm.prior(h, a), rssm.posterior(torch.zeros(3, 12), h, a)):
        assert g.std.mean().item() == pytest.approx(0.1, rel=0.3)
    with pytest.raises(ValueError, match="init_std"):
        RSSMConfig(min_std=0.1, init_std=0.05)


@pytest.mark.parametrize("mode", ["wm", "bc"])
def test_small_preset_is_the_shipped_models_config(mode):
    """`wmgen train --preset small --mode M` builds exactly the shipped checkpoint's network and
    loss (checkpoints/README.md: the commands there reproduce the shipped models)."""
    import json
    from dataclasses import replace
    from pathlib import Path

    from wmgen.model.presets import model_preset
    from wmgen.model.world_model import WorldModelConfig
    from wmgen.sim.config import SensorConfig

    path = Path(__file__).resolve().parents[1] / "checkpoints" / f"small-{mode}" / "config.json"
    if not path.is_file():
        pytest.skip(f"{path} is not in this checkout")
    saved = json.loads(path.read_text())
    shipped = WorldModelConfig.from_dict(saved["model"])
    preset = replace(model_preset("small", SensorConfig.from_dict(saved["sensors"])), mode=mode)
    if mode == "bc":  # bc has no KL: its settings are irrelevant (the bc checkpoint predates them)
        kl = {f: getattr(shipped.loss, f) for f in ("kl_weight", "kl_rep", "history_kl_grad")}
        preset = replace(preset, loss=replace(preset.loss, **kl))
    # the camera rig is recorded from the sensors since the grid layout; the vector layout does not read it
    assert preset == replace(shipped, cameras=preset.cameras)
