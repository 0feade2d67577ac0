"""Named model sizes shared by the CLI and the tests.

``tiny``  — tests: seconds on a CPU.
``small`` — trains on a 2-core CPU in under an hour.
``paper`` — the paper's scale: DINOv2 ViT-S/14 featurizer, 512-d o_t and s_t,
            224×224 camera, 192×192 BEV; for GPUs.
``tiny-bev``, ``small-bev`` — the same encoders with the scene-grid state
            (``latent="bev"``): cameras and the range scan lifted into an ego-centred grid
            that the ego's motion warps (``wmgen.model.grid_rssm``).

The sensor geometry (cameras, image and BEV sizes) comes from the dataset the
model trains on, so a preset is combined with the dataset's ``SensorConfig``.
"""

from __future__ import annotations

from dataclasses import fields, is_dataclass, replace

from wmgen.model.encoder import EncoderConfig
from wmgen.model.grid import GridConfig
from wmgen.model.policy import PolicyConfig
from wmgen.model.rssm import RSSMConfig
from wmgen.model.vit import ViTConfig
from wmgen.model.world_model import LossConfig, WorldModelConfig
from wmgen.sim.config import BEV_CLASSES, SENSOR_PRESETS, SensorConfig

MODEL_PRESETS: dict[str, WorldModelConfig] = {
    "tiny": WorldModelConfig(
        encoder=EncoderConfig(
            vit=ViTConfig(image_size=32, patch_size=8, dim=32, depth=1, heads=2),
            dim=32, heads=8, blocks=4, obs_dim=32, route_grid=8,
        ),
        rssm=RSSMConfig(state_dim=16, history_dim=32, hidden_dim=32, action_embed_dim=8),
        policy=PolicyConfig(hidden_dim=32),
        decoder_config={"style_dim": 32, "base_channels": 32, "min_channels": 16},
        image_size=32, bev_size=32,
    ),
    "small": WorldModelConfig(
        encoder=EncoderConfig(
            vit=ViTConfig(image_size=64, patch_size=8, dim=96, depth=3, heads=4),
            dim=96, heads=8, blocks=4, obs_dim=128, route_grid=16,
        ),
        rssm=RSSMConfig(state_dim=64, history_dim=128, hidden_dim=128, action_embed_dim=16),
        # The shipped small checkpoints' settings (checkpoints/README.md, docs/results.md): the
        # policy reads [s_t, H_t-1]; the action L1 weighted 10 (at 1 it was ~3 % of the loss). The
        # KL: at weight 1 the posterior collapsed and the wm policy's acceleration was a constant
        # (driving score 43.8); at 0.01, 65.9. Weighted 0.1 with the posterior side at 0.001 (so
        # 1e-4 overall, as at 0.01) and none of the dynamics KL's gradient into H_t-1, the GRU or
        # the encoder (history_kl_grad 0), it drives level with BC over three training seeds (71.4,
        # 69.7, 69.6; BC 71.4, 71.5): the KL trains the prior and the policy, not the representation.
        policy=PolicyConfig(hidden_dim=128, use_history=True),
        loss=LossConfig(decode_frames=4, action_weight=10.0, kl_weight=0.1, kl_rep=0.001, history_kl_grad=0.0),
        decoder_config={"style_dim": 96, "base_channels": 64, "min_channels": 16},
        image_size=64, bev_size=64,
    ),
    "paper": WorldModelConfig(
        encoder=EncoderConfig(
            # ViT-S/14 (DINOv2-small): load real weights with --featurizer-weights
            vit=ViTConfig(image_size=224, patch_size=14, dim=384, depth=12, heads=6, layerscale_init=1e-5,
                          pos_grid=37),
            dim=384, heads=8, blocks=4, obs_dim=512, route_grid=24,
        ),
        rssm=RSSMConfig(state_dim=512, history_dim=1024, hidden_dim=1024, action_embed_dim=64),
        policy=PolicyConfig(hidden_dim=512),
        decoder_config={"style_dim": 512, "base_channels": 512, "min_channels": 64},
        image_size=224, bev_size=192,
    ),
}
# The grid presets' KL trains the prior and, through the warp, the policy, but not the
# representation (no gradient into the history, the posterior's side at 0.001; the posterior
# starts at σ 0.2): a KL reaching the representation kept the cars out of the state
# (docs/scene-grid.md, "The KL's footing").
_GRID_LOSS = LossConfig(decode_frames=4, action_weight=10.0, kl_weight=1.0, kl_dyn=0.5, kl_rep=0.001,
                        free_nats=0.5, history_kl_grad=0.0)
MODEL_PRESETS["tiny-bev"] = replace(
    MODEL_PRESETS["tiny"], latent="bev", loss=_GRID_LOSS, rssm=replace(MODEL_PRESETS["tiny"].rssm, init_std=0.2),
    grid=GridConfig(cell_m=4.0, ahead_m=32.0, behind_m=8.0, side_m=16.0, state_channels=4, history_channels=8,
                    hidden_channels=8, feature_channels=8, heights=(0.5, 1.5), policy_channels=4, policy_route=True,
                    posterior_ego=False),
    decoder_config={"style_dim": 32, "base_channels": 32, "min_channels": 16, "grid_channels": 8},
)
# small-bev's state also holds the range scan (grid.scan_head): its term asks the state for the car
# the expert brakes for, beyond the BEV's reach, and for its closing speed (docs/scene-grid.md).
# The scan's beams and reach are the small sensors' until a dataset's sensors replace them.
MODEL_PRESETS["small-bev"] = replace(
    MODEL_PRESETS["small"], latent="bev", grid=GridConfig(policy_route=True, posterior_ego=False, scan_head=True),
    loss=_GRID_LOSS, range_beams=SENSOR_PRESETS["small"].range.beams, range_max_m=SENSOR_PRESETS["small"].range.max_range_m,
    rssm=replace(MODEL_PRESETS["small"].rssm, init_std=0.2),
    decoder_config={"style_dim": 96, "base_channels": 64, "min_channels": 16, "grid_channels": 32,
                    "skip": True, "equalized_lr": False, "data_prior": True, "appearance_dim": 8},
)


def model_preset(name: str, sensors: SensorConfig | None = None, **overrides) -> WorldModelConfig:
    """The preset ``name``, fitted to ``sensors`` (the dataset's), with field overrides."""
    if name not in MODEL_PRESETS:
        raise ValueError(f"unknown model preset {name!r}; known presets: {', '.join(MODEL_PRESETS)}")
    cfg = MODEL_PRESETS[name]
    if sensors is not None:
        cam = sensors.cameras[0]
        if cam.width != cam.height:
            raise ValueError(
                f"sensors.cameras: the model needs square images, got {cam.width}x{cam.height}"
            )
        patch = cfg.encoder.vit.patch_size
        if cam.width % patch:
            raise ValueError(
                f"camera width {cam.width} is not a multiple of the preset's ViT patch size {patch}; "
                f"collect with a matching --preset"
            )
        vit = replace(cfg.encoder.vit, image_size=cam.width)
        scan = getattr(sensors, "range", None)
        cfg = replace(
            cfg, encoder=replace(cfg.encoder, vit=vit), num_cameras=len(sensors.cameras),
            image_size=cam.width, bev_size=sensors.bev.size, bev_classes=len(BEV_CLASSES),
            bev_resolution=sensors.bev.resolution, bev_ego_row=sensors.bev.ego_row,
            cameras=camera_rig(sensors),
            range_beams=scan.beams if scan is not None else 0,
            range_max_m=scan.max_range_m if scan is not None else 100.0,
        )
    return apply_overrides(cfg, overrides)


def camera_rig(sensors: SensorConfig) -> list[dict]:
    """Each camera's pinhole K and camera-to-ego T_E_C as nested lists (``WorldModelConfig.cameras``)."""
    return [{"intrinsics": c.intrinsics().tolist(), "extrinsics": c.extrinsics().tolist()} for c in sensors.cameras]


def apply_overrides(cfg, overrides: dict):
    """Dataclass ``cfg`` with fields replaced; dotted keys reach nested configs
    (``encoder.featurizer_weights``, ``rssm.state_dim``, ``decoder_config.style_dim``).

    The fields of one config are replaced together, so checks that relate two fields
    (``rssm.init_std`` > ``rssm.min_std``) see the final values whatever the order given."""
    changes: dict = {}
    nested: dict[str, dict] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if not is_dataclass(cfg) or head not in {f.name for f in fields(cfg)}:
            names = ", ".join(f.name for f in fields(cfg)) if is_dataclass(cfg) else "-"
            raise ValueError(f"unknown model config field {key!r}; fields here: {names}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            changes[head] = value
    for head, sub in nested.items():
        current = changes.get(head, getattr(cfg, head))
        if isinstance(current, dict):
            for rest, value in sub.items():
                current = {**current, **_nest(rest, value)}
        else:
            current = apply_overrides(current, sub)
        changes[head] = current
    return replace(cfg, **changes) if changes else cfg


def _nest(dotted: str, value) -> dict:
    head, _, rest = dotted.partition(".")
    return {head: _nest(rest, value) if rest else value}
