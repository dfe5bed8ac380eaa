"""Encoder ablation (paper table "ablations" (a)): MAE, SigLIP2 and DINOv3 in place of V-JEPA 2, Stage 2 only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

transformers = pytest.importorskip("transformers")

from navsim_wajepa.agent.agent import WAJEPAAgent  # noqa: E402
from navsim_wajepa.agent.config import WAJEPAAgentConfig  # noqa: E402
from navsim_wajepa.devkit import TrajectorySampling  # noqa: E402
from navsim_wajepa.model.image_encoders import (  # noqa: E402
    IMAGE_ENCODER_FAMILIES,
    ImageEncoderError,
    build_image_encoder,
    load_image_encoder_weights,
)
from navsim_wajepa.model.masking import MaskingConfig  # noqa: E402
from navsim_wajepa.model.wajepa import WAJEPA, WAJEPAConfig  # noqa: E402

SMALL = {"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64}
SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)


def _video(batch: int = 2, frames: int = 4, height: int = 32, width: int = 64, seed: int = 0) -> torch.Tensor:
    return torch.randn(batch, 3, frames, height, width, generator=torch.Generator().manual_seed(seed))


def _model_config(family: str, **overrides) -> WAJEPAConfig:
    base = dict(encoder_family=family, encoder_arch="vit_tiny", activation_checkpointing=False, image_size=(32, 64),
                predictor_width=32, predictor_depth=1, predictor_heads=2)
    if family == "vjepa2":
        base["encoder_overrides"] = {"embed_dim": 32, "num_heads": 2}
    else:
        base["encoder_overrides"] = dict(SMALL)
    base.update(overrides)
    return WAJEPAConfig(**base)


@pytest.mark.parametrize("family", IMAGE_ENCODER_FAMILIES)
def test_image_encoder_gives_the_vjepa2_token_grid_and_the_same_predictor(family):
    reference = WAJEPA(_model_config("vjepa2"))
    model = WAJEPA(_model_config(family))
    assert model.history_grid == reference.history_grid == (2, 2, 4)
    assert model.future_grid == reference.future_grid == (4, 2, 4)
    predictor_shapes = {k: v.shape for k, v in model.predictor.state_dict().items()}
    assert predictor_shapes == {k: v.shape for k, v in reference.predictor.state_dict().items()}
    tokens = model.encode_context(torch.randint(0, 256, (2, 4, 4, 3, 32, 64), dtype=torch.uint8))
    assert tokens.shape == (2, 4 * 2 * 2 * 4, 32) and torch.isfinite(tokens).all()


@pytest.mark.parametrize("family", IMAGE_ENCODER_FAMILIES)
def test_each_tubelet_token_is_the_mean_of_its_two_frames(family):
    backbone = build_image_encoder(family, overrides=SMALL).eval()
    video = _video()
    with torch.no_grad():
        tokens = backbone(video)  # [B, 2 * 8, D]
        for tubelet in range(2):
            first = backbone.frame_tokens(video[:, :, 2 * tubelet])
            second = backbone.frame_tokens(video[:, :, 2 * tubelet + 1])
            torch.testing.assert_close(tokens[:, 8 * tubelet: 8 * (tubelet + 1)], (first + second) / 2)


def test_mae_keeps_every_patch_in_grid_order():
    backbone = build_image_encoder("mae", overrides=SMALL).eval()
    frames = _video()[:, :, 0]
    with torch.no_grad():
        ours = backbone.frame_tokens(frames)
        # HF's own forward with a random shuffle: with mask_ratio 0 no patch is dropped, and the
        # encoder is permutation-equivariant, so un-shuffling with ids_restore gives the grid order.
        noise = torch.rand(frames.shape[0], ours.shape[1], generator=torch.Generator().manual_seed(1))
        output = backbone.model(pixel_values=frames, noise=noise, interpolate_pos_encoding=True)
    shuffled = output.last_hidden_state[:, 1:]
    restored = torch.gather(shuffled, 1, output.ids_restore[..., None].expand(-1, -1, shuffled.shape[-1]))
    assert ours.shape[1] == (32 // 16) * (64 // 16)
    torch.testing.assert_close(ours, restored, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(ours, shuffled, atol=1e-3)  # the shuffle was real


def test_dinov3_drops_class_and_register_tokens_and_rope_augmentation_is_off():
    backbone = build_image_encoder("dinov3", overrides=dict(SMALL, num_register_tokens=4))
    assert backbone.num_prefix_tokens == 5
    backbone.train()  # DINOv3's RoPE jitter would act here if it were on
    frames = _video()[:, :, 0]
    with torch.no_grad():
        first, second = backbone.frame_tokens(frames), backbone.frame_tokens(frames)
    assert first.shape == (2, 8, 32)
    torch.testing.assert_close(first, second)


@pytest.mark.parametrize("family", IMAGE_ENCODER_FAMILIES)
def test_weights_load_from_a_saved_hugging_face_checkpoint(family, tmp_path):
    released = build_image_encoder(family, overrides=SMALL).eval()
    released.model.save_pretrained(tmp_path / family)
    loaded = build_image_encoder(family, checkpoint=str(tmp_path / family))  # architecture from config.json
    load_image_encoder_weights(loaded, str(tmp_path / family))
    loaded.eval()
    video = _video()
    with torch.no_grad():
        torch.testing.assert_close(loaded(video), released(video))


def test_siglip2_loads_the_vision_tower_of_a_full_siglip_checkpoint(tmp_path):
    # The fixed-resolution SigLIP2 releases are full SigLIP (text + vision) checkpoints.
    config = transformers.SiglipConfig(
        text_config=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, vocab_size=100),
        vision_config=dict(SMALL, image_size=64, patch_size=16),
    )
    full = transformers.SiglipModel(config).eval()
    full.save_pretrained(tmp_path / "siglip2")
    loaded = build_image_encoder("siglip2", checkpoint=str(tmp_path / "siglip2"))
    load_image_encoder_weights(loaded, str(tmp_path / "siglip2"))
    loaded.eval()
    frames = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        expected = full.vision_model(pixel_values=frames).last_hidden_state
        torch.testing.assert_close(loaded.frame_tokens(frames), expected)


def test_mae_loads_the_encoder_of_a_pretraining_checkpoint(tmp_path):
    # facebook/vit-mae-large is a ViTMAEForPreTraining checkpoint: encoder under "vit.", plus the decoder.
    config = transformers.ViTMAEConfig(**SMALL, image_size=64, patch_size=16, decoder_hidden_size=16,
                                       decoder_num_hidden_layers=1, decoder_num_attention_heads=2,
                                       decoder_intermediate_size=32)
    full = transformers.ViTMAEForPreTraining(config).eval()
    full.save_pretrained(tmp_path / "mae")
    loaded = build_image_encoder("mae", checkpoint=str(tmp_path / "mae"))
    load_image_encoder_weights(loaded, str(tmp_path / "mae"))
    for name, tensor in full.vit.state_dict().items():
        torch.testing.assert_close(loaded.model.state_dict()[name], tensor, msg=name)
    assert loaded.model.config.mask_ratio == 0.0  # the release says 0.75


def test_checkpoint_missing_encoder_layers_is_an_error_naming_them(tmp_path):
    build_image_encoder("dinov3", overrides=SMALL).model.save_pretrained(tmp_path / "two_layers")
    deeper = build_image_encoder("dinov3", checkpoint=str(tmp_path / "two_layers"), overrides={"num_hidden_layers": 3})
    with pytest.raises(ImageEncoderError, match=r"missing: .*layer\.2\."):
        load_image_encoder_weights(deeper, str(tmp_path / "two_layers"))


def test_checkpoint_with_extra_or_mis_shaped_encoder_tensors_is_an_error(tmp_path):
    build_image_encoder("dinov3", overrides=SMALL).model.save_pretrained(tmp_path / "two_layers")
    shallower = build_image_encoder("dinov3", checkpoint=str(tmp_path / "two_layers"), overrides={"num_hidden_layers": 1})
    with pytest.raises(ImageEncoderError, match=r"not in the model: .*layer\.1\."):  # never a silent truncation
        load_image_encoder_weights(shallower, str(tmp_path / "two_layers"))
    wider = build_image_encoder("dinov3", checkpoint=str(tmp_path / "two_layers"), overrides={"hidden_size": 48})
    with pytest.raises(ImageEncoderError, match=r"mis-shaped .*embeddings\.cls_token"):
        load_image_encoder_weights(wider, str(tmp_path / "two_layers"))


def test_bad_overrides_and_families_are_clear_errors(tmp_path):
    with pytest.raises(ImageEncoderError, match="has no field"):
        build_image_encoder("mae", overrides={"hiden_size": 32})
    with pytest.raises(ValueError, match="encoder_family must be one of"):
        WAJEPAConfig(encoder_family="clip")
    with pytest.raises(ImageEncoderError, match="no readable dinov3 config.json"):
        build_image_encoder("dinov3", checkpoint=str(tmp_path / "nowhere"))


def test_image_encoders_are_stage2_only_and_whole_frame():
    with pytest.raises(ValueError, match="is Stage 2 only"):
        _model_config("dinov3", stage=1, masking=MaskingConfig(strategy="full"))
    with pytest.raises(ValueError, match="has no Stage 1"):
        WAJEPAAgentConfig(encoder_family="mae", stage1_checkpoint="stage1.ckpt")
    backbone = build_image_encoder("mae", overrides=SMALL)
    with pytest.raises(ValueError, match="Patch-mask needs the V-JEPA 2"):
        backbone(_video(), keep=torch.zeros(2, 3, dtype=torch.int64))


@pytest.mark.parametrize("family", IMAGE_ENCODER_FAMILIES)
def test_every_trainable_parameter_gets_a_gradient(family):
    # DDP (find_unused_parameters=False) refuses parameters that never receive a gradient.
    model = WAJEPA(_model_config(family))
    with torch.no_grad():  # open the adaLN-Zero gates so that every path carries gradient
        for param in model.predictor.parameters():
            if param.abs().sum() == 0:
                param.normal_(0, 0.02)
    history = torch.randint(0, 256, (2, 4, 4, 3, 32, 64), dtype=torch.uint8)
    future = torch.randint(0, 256, (2, 4, 8, 3, 32, 64), dtype=torch.uint8)
    loss, _ = model.stage2_loss(model.encode_context(history), future, torch.randn(2, 8, 3), torch.randn(2, 4, 3),
                                torch.randn(2, 8))
    loss.backward()
    unused = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert unused == []


@pytest.mark.parametrize("family", IMAGE_ENCODER_FAMILIES)
def test_full_size_image_encoders_are_vit_large_with_the_paper_token_grid(family):
    with torch.device("meta"):
        model = WAJEPA(WAJEPAConfig(encoder_family=family))
    assert model.history_grid == (2, 16, 32) and model.future_grid == (4, 16, 32)
    encoder_params = sum(p.numel() for p in model.encoder.backbone.parameters())
    assert 300e6 < encoder_params < 306e6, encoder_params  # ViT-L/16 (V-JEPA 2's is 303.9M)
    assert model.embed_dim == 1024


def _agent(family: str, **overrides) -> WAJEPAAgent:
    base = dict(encoder_family=family, encoder_overrides=dict(SMALL), activation_checkpointing=False,
                image_size=(32, 64), predictor_width=32, predictor_depth=1, predictor_heads=2, warmup_steps=2,
                total_steps=50, lr_encoder=1e-3, lr_scene_projector=1e-3, lr_predictor=1e-3, autocast_dtype=None,
                action_std=[1.0, 1.0, 1.0])
    base.update(overrides)
    return WAJEPAAgent(SAMPLING, WAJEPAAgentConfig(**base))


def _batch(batch: int = 2, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    smooth = torch.nn.functional.interpolate(torch.rand(batch * 48, 3, 4, 8, generator=gen), size=(32, 64),
                                             mode="bilinear", align_corners=False)
    images = (smooth * 255).to(torch.uint8).view(batch, 4, 12, 3, 32, 64)
    features = {"cameras": images[:, :, :4].contiguous(), "ego_state": torch.randn(batch, 8, generator=gen),
                "history_actions": torch.randn(batch, 4, 3, generator=gen)}
    targets = {"future_cameras": images[:, :, 4:].contiguous(), "trajectory": torch.randn(batch, 8, 3, generator=gen)}
    return features, targets


def test_agent_with_an_image_encoder_trains_the_encoder_through_navsims_loop_shape():
    torch.manual_seed(0)
    agent = _agent("dinov3")
    features, targets = _batch()
    optimizer = agent.get_optimizers()["optimizer"]
    before = [p.detach().clone() for p in agent.model.encoder.backbone.parameters()]
    agent.train()
    losses = []
    for _ in range(60):
        loss = agent.compute_loss(features, targets, agent.forward(features))  # NAVSIM's _step
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        agent.model.update_target_encoder(0.9)
        losses.append(float(loss.detach()))
    # Flow time and noise are drawn anew each step, so the loss is noisy: compare window means.
    assert np.mean(losses[-10:]) < 0.8 * np.mean(losses[:5]), losses
    moved = [not torch.equal(a, b) for a, b in zip(before, agent.model.encoder.backbone.parameters())]
    assert sum(moved) > len(moved) // 2  # the encoder is fine-tuned (lr_encoder), not frozen
    agent.eval()
    with torch.no_grad():
        trajectory = agent.forward(features)["trajectory"]
    assert trajectory.shape == (2, 8, 3) and torch.isfinite(trajectory).all()


def test_agent_initialises_from_the_image_encoders_checkpoint_and_its_ema_target_starts_equal(tmp_path):
    released = build_image_encoder("mae", overrides=SMALL)
    released.model.save_pretrained(tmp_path / "mae")
    agent = _agent("mae", encoder_overrides={}, encoder_checkpoint=str(tmp_path / "mae"))
    for name, tensor in released.state_dict().items():
        torch.testing.assert_close(agent.model.encoder.backbone.state_dict()[name], tensor, msg=name)
        torch.testing.assert_close(agent.model.target_encoder.state_dict()[name], tensor, msg=name)


def test_missing_transformers_gives_an_install_hint(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers -> ImportError
    with pytest.raises(ImageEncoderError, match=r"needs transformers with DINOv3ViTModel .*\[encoders\]"):
        build_image_encoder("dinov3", overrides=SMALL)


def test_checkpoint_from_another_transformers_version_says_so(tmp_path):
    from navsim_wajepa.devkit.training import AgentLightningModule
    from navsim_wajepa.model.checkpoint import CheckpointError
    from navsim_wajepa.train.callbacks import SOFTWARE_KEY, EMATargetCallback

    trained = _agent("siglip2")
    checkpoint = {"state_dict": AgentLightningModule(trained).state_dict()}
    EMATargetCallback().on_save_checkpoint(None, None, checkpoint)  # what Lightning calls when it saves
    assert checkpoint[SOFTWARE_KEY]["transformers"] == transformers.__version__
    torch.save(checkpoint, tmp_path / "same.ckpt")
    scored = WAJEPAAgent(SAMPLING, trained.config, checkpoint_path=str(tmp_path / "same.ckpt"))
    scored.initialize()  # same version: loads
    # Another major version names the encoder's parameters differently (simulated: one key renamed).
    prefix = "agent.model.encoder.backbone.model."
    first = next(k for k in checkpoint["state_dict"] if k.startswith(prefix))
    renamed = {(prefix + "other_layout." + k[len(prefix):] if k == first else k): v
               for k, v in checkpoint["state_dict"].items()}
    torch.save({"state_dict": renamed, SOFTWARE_KEY: {"transformers": "4.0.0-other"}}, tmp_path / "other.ckpt")
    other = WAJEPAAgent(SAMPLING, trained.config, checkpoint_path=str(tmp_path / "other.ckpt"))
    with pytest.raises(CheckpointError, match="written with transformers 4.0.0-other"):
        other.initialize()
