"""Stage-1 and Stage-2 WA-JEPA models: losses, EMA target, stop-gradient, seeds as a batch axis."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from navsim_wajepa.model.wajepa import WAJEPA, WAJEPAConfig, ema_update

H, W = 32, 64


def tiny_config(**overrides) -> WAJEPAConfig:
    base = dict(stage=2, encoder_arch="vit_tiny", activation_checkpointing=False, image_size=(H, W), predictor_width=32,
                predictor_depth=2, predictor_heads=4, num_cameras=2)
    base.update(overrides)
    return WAJEPAConfig(**base)


def clips(batch: int = 2, frames: int = 12, cams: int = 2, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, cams, frames, 3, H, W), dtype=torch.uint8, generator=g)


def stage2_inputs(batch: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, 8, 3, generator=g), torch.randn(batch, 4, 3, generator=g),
            torch.randn(batch, 8, generator=g))


def test_ema_update_is_mu_theta_bar_plus_one_minus_mu_theta():
    target, online = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in target.parameters()]
    ema_update(target, online, 0.9)
    for new, old, src in zip(target.parameters(), before, online.parameters()):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * src.detach())


def test_model_ema_step_moves_target_towards_online_encoder():
    model = WAJEPA(tiny_config(stage=1))
    with torch.no_grad():
        for p in model.encoder.backbone.parameters():
            p.add_(1.0)
    before = [p.clone() for p in model.target_encoder.parameters()]
    model.update_target_encoder(0.75)
    for new, old, src in zip(model.target_encoder.parameters(), before, model.encoder.backbone.parameters()):
        torch.testing.assert_close(new, 0.75 * old + 0.25 * src.detach())


def test_targets_receive_no_gradient_and_target_encoder_is_frozen():
    model = WAJEPA(tiny_config(stage=1))
    x = clips()
    # adaLN-Zero: at initialisation only the zero-initialised heads get gradient; one step
    # opens the path back to the encoder.
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    for step in range(3):
        opt.zero_grad()
        loss, _ = model.stage1_loss(x[:, :, :4], x[:, :, 4:], generator=torch.Generator().manual_seed(step))
        loss.backward()
        if step < 2:
            opt.step()
    assert all(p.grad is None for p in model.target_encoder.parameters())
    assert all(not p.requires_grad for p in model.target_encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoder.backbone.parameters())


def test_stage1_loss_covers_only_masked_future_tokens():
    model = WAJEPA(tiny_config(stage=1))
    x = clips()
    g = torch.Generator().manual_seed(3)
    _, logs = model.stage1_loss(x[:, :, :4], x[:, :, 4:], generator=g)
    pred, target = model.predict_future_one_step(x[:, :, :4], x[:, :, 4:], generator=g)
    # Hybrid: the Full-mask rows count every future token, the Patch-mask rows fewer.
    assert 0 < logs["masked_tokens"] <= model.num_future_tokens
    assert pred.shape == target.shape == (2, model.num_future_tokens, model.embed_dim)


def test_stage1_patch_mask_feeds_visible_future_tokens_to_the_condition():
    from navsim_wajepa.model.masking import MaskingConfig

    model = WAJEPA(tiny_config(stage=1, masking=MaskingConfig(strategy="patch")))
    x = clips()
    from navsim_wajepa.model.masking import sample_future_masks

    masks = sample_future_masks(2, 2, model.future_grid, model.cfg.masking, generator=torch.Generator().manual_seed(0))
    cond = model.future_condition(x[:, :, 4:], masks)
    visible = ~masks.target.flatten(1)
    assert visible.any()
    # Visible positions hold encoder tokens, masked positions the mask token.
    assert not torch.allclose(cond[visible], model.mask_token.expand_as(cond[visible]))
    torch.testing.assert_close(cond[~visible], model.mask_token.expand_as(cond[~visible]))


def _action_params(model: WAJEPA):
    names = set(model.predictor.action_parameter_names())
    return [(n, p) for n, p in model.predictor.named_parameters() if n in names]


def test_scene_loss_does_not_reach_action_stream():
    model = WAJEPA(tiny_config(lambda_act=0.0))
    _train_steps(model)
    action_params = _action_params(model)
    assert action_params
    for name, p in action_params:
        assert p.grad is None or torch.count_nonzero(p.grad) == 0, name


def _train_steps(model: WAJEPA, steps: int = 3):
    """Run ``steps`` SGD steps (adaLN-Zero needs one before gradients reach the inputs) and
    leave the last step's gradients in place."""
    x = clips()
    actions, hist, ego = stage2_inputs()
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    for step in range(steps):
        opt.zero_grad()
        z = model.encode_context(x[:, :, :4])
        loss, _ = model.stage2_loss(z, x[:, :, 4:], actions, hist, ego, generator=torch.Generator().manual_seed(step))
        loss.backward()
        if step < steps - 1:
            opt.step()


def test_action_loss_reaches_scene_streams_and_encoder():
    model = WAJEPA(tiny_config(lambda_future=0.0))
    _train_steps(model)
    action_names = set(model.predictor.action_parameter_names())
    scene_grads = [p.grad for n, p in model.predictor.named_parameters()
                   if n not in action_names and ".future." in f".{n}" and p.grad is not None]
    assert any(torch.count_nonzero(g) > 0 for g in scene_grads)
    assert any(p.grad is not None and torch.count_nonzero(p.grad) > 0 for p in model.encoder.backbone.parameters())


@pytest.mark.parametrize("causal", [False, True])
def test_seed_alone_equals_seed_inside_a_batch_of_ten(causal):
    model = WAJEPA(tiny_config(causal_context=causal), build_target_encoder=False).double().eval()
    with torch.no_grad():  # leave the adaLN-Zero initialisation, whose x-prediction is constant
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x = clips()
    _, hist, ego = stage2_inputs()
    z = model.encode_context(x[:, :, :4].double() / 255.0)
    ten = model.sample_actions(z, hist.double(), ego.double(), list(range(10)))["actions"]
    alone = model.sample_actions(z, hist.double(), ego.double(), [7])["actions"]
    assert ten.shape == (2, 10, 8, 3)
    torch.testing.assert_close(alone[:, 0], ten[:, 7], rtol=1e-9, atol=1e-9)
    assert not torch.allclose(ten[:, 0], ten[:, 1])
    # Scene order does not matter either.
    flipped = model.sample_actions(z.flip(0), hist.double().flip(0), ego.double().flip(0), [7])["actions"]
    torch.testing.assert_close(flipped.flip(0)[:, 0], ten[:, 7], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("design", ["joint", "cascaded"])
def test_scene_seeds_give_every_scene_its_own_noise_and_keep_seeds_a_batch_axis(design):
    model = WAJEPA(tiny_config(stage2_design=design), build_target_encoder=False).double().eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x = clips(batch=1)
    _, hist, ego = stage2_inputs(batch=1)
    z = model.encode_context(x[:, :, :4].double() / 255.0)
    twice = lambda t: t.expand(2, *t.shape[1:]).clone()  # noqa: E731  (the same scene twice)
    z2, hist2, ego2 = twice(z), twice(hist.double()), twice(ego.double())
    shared = model.sample_actions(z2, hist2, ego2, [3, 4])["actions"]
    torch.testing.assert_close(shared[0], shared[1], rtol=0, atol=0)  # shared noise: equal inputs, equal plans
    own = model.sample_actions(z2, hist2, ego2, [3, 4], scene_seeds=[10, 11])["actions"]
    assert not torch.allclose(own[0], own[1])  # per-scene noise: the same scene as scene 10 and 11 differs
    alone = model.sample_actions(z2[1:], hist2[1:], ego2[1:], [4], scene_seeds=[11])["actions"]
    torch.testing.assert_close(alone[0, 0], own[1, 1], rtol=1e-9, atol=1e-9)  # alone equals inside the batch
    with pytest.raises(ValueError, match="scene_seeds has 1 entries for a batch of 2"):
        model.sample_actions(z2, hist2, ego2, [3], scene_seeds=[0])


def test_scene_stream_seed_mixes_seed_and_scene_and_refuses_negatives():
    from navsim_wajepa.model.flow import scene_stream_seed

    streams = {scene_stream_seed(k, i) for k in range(10) for i in range(100)}
    assert len(streams) == 1000 and scene_stream_seed(1, 0) != scene_stream_seed(0, 1)
    assert scene_stream_seed(3, 7) == scene_stream_seed(3, 7)
    with pytest.raises(ValueError, match="non-negative"):
        scene_stream_seed(-1, 0)


@pytest.mark.parametrize("design,objective,causal", [("joint", "flow", True), ("joint", "regression", False),
                                                     ("joint", "none", False), ("cascaded", "flow", False),
                                                     ("cascaded", "none", False), ("cascaded", "flow", True)])
def test_every_stage2_ablation_trains_and_samples(design, objective, causal):
    model = WAJEPA(tiny_config(stage2_design=design, future_objective=objective, causal_context=causal))
    x = clips()
    actions, hist, ego = stage2_inputs()
    z = model.encode_context(x[:, :, :4])
    loss, logs = model.stage2_loss(z, x[:, :, 4:], actions, hist, ego)
    loss.backward()
    assert torch.isfinite(loss)
    unused = [n for n, p in model.named_parameters()
              if p.requires_grad and p.grad is None and not n.startswith("target_encoder.")]
    assert not unused, f"parameters without gradient (DDP would refuse them): {unused[:5]}"
    sampled = model.sample_actions(z.detach(), hist, ego, [0, 1])["actions"]
    assert sampled.shape == (2, 2, 8, 3) and torch.isfinite(sampled).all()
    if objective == "none":
        assert model.target_encoder is None


def test_default_stage2_trains_every_parameter():
    model = WAJEPA(tiny_config())
    x = clips()
    actions, hist, ego = stage2_inputs()
    loss, _ = model.stage2_loss(model.encode_context(x[:, :, :4]), x[:, :, 4:], actions, hist, ego)
    loss.backward()
    unused = [n for n, p in model.named_parameters()
              if p.requires_grad and p.grad is None and not n.startswith("target_encoder.")]
    assert not unused, unused[:5]


def test_parameter_groups_split_encoder_projector_predictor():
    model = WAJEPA(tiny_config())
    groups = model.parameter_groups()
    assert all(n.startswith("encoder.backbone.") for n, _ in groups["encoder"])
    assert groups["scene_projector"] and all("scene_projector" in n for n, _ in groups["scene_projector"])
    total = sum(len(v) for v in groups.values())
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert total == len(trainable)


def test_full_size_default_builds_on_meta_device():
    cfg = WAJEPAConfig()
    with torch.device("meta"):
        model = WAJEPA(cfg, build_target_encoder=False)
    encoder_params = sum(p.numel() for p in model.encoder.backbone.parameters())
    assert encoder_params == 303_885_312
    assert model.history_grid == (2, 16, 32) and model.future_grid == (4, 16, 32)
    assert model.num_future_tokens == 4 * 2048


def test_config_rejects_unknown_ablation_values():
    with pytest.raises(ValueError, match="future_objective"):
        tiny_config(future_objective="diffusion")
    with pytest.raises(ValueError, match="stage2_design"):
        tiny_config(stage2_design="parallel")
    with pytest.raises(ValueError, match="even"):
        dataclasses.replace(tiny_config(), history_frames=3)


def test_causal_sampling_reuses_one_context_cache_for_every_step_and_seed(monkeypatch):
    model = WAJEPA(tiny_config(causal_context=True), build_target_encoder=False).eval()
    calls = []
    original = model.predictor.encode_context
    monkeypatch.setattr(model.predictor, "encode_context", lambda ctx: calls.append(ctx.shape[0]) or original(ctx))
    z = model.encode_context(clips()[:, :, :4])
    _, hist, ego = stage2_inputs()
    model.sample_actions(z, hist, ego, list(range(10)))
    assert calls == [2]  # once, for the 2 scenes: not per step (4) or per seed (10)


def test_blind_model_gives_the_same_output_whatever_the_images():
    model = WAJEPA(tiny_config(blind=True), build_target_encoder=False).eval()
    _, hist, ego = stage2_inputs()
    a = model.sample_actions(model.encode_context(clips(seed=1)[:, :, :4]), hist, ego, [0, 1])["actions"]
    b = model.sample_actions(model.encode_context(clips(seed=2)[:, :, :4]), hist, ego, [0, 1])["actions"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    seeing = WAJEPA(tiny_config(blind=False), build_target_encoder=False).eval()
    seeing.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert not torch.allclose(seeing.encode_context(clips(seed=1)[:, :, :4]), seeing.encode_context(clips(seed=2)[:, :, :4]))
