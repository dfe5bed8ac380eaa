from __future__ import annotations

import dataclasses

import pytest
import torch

from navsim_wajepa.model.predictor import JointPredictor, PredictorConfig

TINY = PredictorConfig(
    width=32, depth=3, num_heads=4, mlp_ratio=2.0, scene_dim=12, target_dim=10, num_cameras=2,
    context_grid=(1, 2, 3), future_grid=(2, 2, 3), action_stream=True, num_action_steps=8,
    history_steps=4, ego_state_dim=8,
)


def tiny(**overrides) -> PredictorConfig:
    return dataclasses.replace(TINY, **overrides)


def randomized(cfg: PredictorConfig, seed: int = 0) -> JointPredictor:
    """A predictor with every parameter random (the DiT zero init would hide most dependencies)."""
    torch.manual_seed(seed)
    model = JointPredictor(cfg)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return model


def inputs(cfg: PredictorConfig, batch: int = 2, seed: int = 1) -> dict:
    gen = torch.Generator().manual_seed(seed)
    out = {
        "context": torch.randn(batch, cfg.num_context_tokens, cfg.scene_dim, generator=gen),
        "t": torch.rand(batch, generator=gen),
    }
    if cfg.future_stream:
        out["future_cond"] = torch.randn(batch, cfg.num_future_tokens, cfg.scene_dim, generator=gen)
        out["z_t"] = torch.randn(batch, cfg.num_future_tokens, cfg.target_dim, generator=gen)
    if cfg.action_stream:
        out["y_t"] = torch.randn(batch, cfg.num_action_steps, cfg.action_dim, generator=gen)
        out["history_actions"] = torch.randn(batch, cfg.history_steps, cfg.history_dim, generator=gen)
        out["ego_state"] = torch.randn(batch, cfg.ego_state_dim, generator=gen)
    return out


def test_zero_init_makes_the_first_forward_output_the_heads_zero_state():
    cfg = tiny()
    torch.manual_seed(0)
    out = JointPredictor(cfg)(**inputs(cfg))
    assert out.future.shape == (2, cfg.num_future_tokens, cfg.target_dim)
    assert out.action.shape == (2, 8, 3)
    assert bool((out.future == 0).all()) and bool((out.action == 0).all())


def _context_kv(model, x):
    with torch.no_grad():
        kv = model(**x, return_context_kv=True).context_cache
    return list(zip(kv.keys, kv.values))


def _same(a, b):
    return [torch.allclose(ka, kb) and torch.allclose(va, vb) for (ka, va), (kb, vb) in zip(a, b)]


def test_causal_context_is_untouched_by_time_future_and_action_tokens():
    cfg = tiny(causal_context=True)
    model = randomized(cfg)
    base = inputs(cfg)
    perturbed = dict(base, z_t=base["z_t"] + 1.0, y_t=base["y_t"] - 1.0, future_cond=base["future_cond"] * 2,
                     history_actions=base["history_actions"] + 1.0, t=base["t"] * 0.5)
    assert all(_same(_context_kv(model, base), _context_kv(model, perturbed)))
    with torch.no_grad():
        assert model(**base, return_context_kv=True).context_cache.reusable
        # The scene stream does see the action tokens in the forward pass (sg blocks only gradients).
        assert not torch.allclose(model(**base).future, model(**dict(base, y_t=base["y_t"] + 1.0)).future)


def test_full_joint_context_is_a_modulated_stream_that_attends_to_future_and_action_tokens():
    """The paper's MMDiT design: the context stream is modulated by t (its first keys already move with t)
    and attends jointly (deeper keys move with the future and action tokens)."""
    cfg = tiny(causal_context=False)
    model = randomized(cfg)
    assert all(hasattr(block.context, "adaLN_modulation") for block in model.blocks)
    base = inputs(cfg)
    by_time = _same(_context_kv(model, base), _context_kv(model, dict(base, t=base["t"] * 0.5)))
    assert not any(by_time)
    by_tokens = _same(_context_kv(model, base), _context_kv(model, dict(base, z_t=base["z_t"] + 1.0, y_t=base["y_t"] - 1.0)))
    assert by_tokens[0] and not any(by_tokens[1:])
    with torch.no_grad():
        assert not model(**base, return_context_kv=True).context_cache.reusable
        assert not torch.allclose(model(**base).future, model(**dict(base, y_t=base["y_t"] + 1.0)).future)


def test_zero_initialised_full_joint_context_stream_starts_as_the_identity():
    cfg = tiny(causal_context=False)
    torch.manual_seed(0)
    model = JointPredictor(cfg)
    for block in model.blocks:
        last = block.context.adaLN_modulation[-1]
        assert bool((last.weight == 0).all()) and bool((last.bias == 0).all())


def test_cached_forward_equals_uncached_forward():
    cfg = tiny(causal_context=True)
    model = randomized(cfg)
    x = inputs(cfg)
    with torch.no_grad():
        plain = model(**x)
        cache = model.encode_context(x["context"])
        cached = model(**dict(x, context=None), context_cache=cache)
    torch.testing.assert_close(cached.future, plain.future, rtol=0, atol=0)
    torch.testing.assert_close(cached.action, plain.action, rtol=0, atol=0)


def test_cache_expanded_for_seeds_equals_running_each_seed_separately():
    # float64: batch 6 and batch 1 use different matmul blockings; in float32 the rounding
    # differences of these large random weights reach 1e-3, in float64 they stay below 1e-10.
    cfg = tiny(causal_context=True)
    model = randomized(cfg).double()
    scenes = {k: v.double() for k, v in inputs(cfg, batch=2).items()}
    seeds = 3
    gen = torch.Generator().manual_seed(9)
    rep = {k: v.repeat_interleave(seeds, dim=0) for k, v in scenes.items() if k != "context"}
    rep["z_t"] = torch.randn(rep["z_t"].shape, generator=gen, dtype=torch.float64)  # own noise per (scene, seed)
    rep["y_t"] = torch.randn(rep["y_t"].shape, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        cache = model.encode_context(scenes["context"])
        batched = model(None, context_cache=cache.expand_seeds(seeds), **rep)
        assert cache.repeat_interleave(seeds).batch_size == 6
        for row in range(6):
            one = {k: v[row:row + 1] for k, v in rep.items()}
            alone = model(scenes["context"][row // seeds:row // seeds + 1], **one)
            torch.testing.assert_close(batched.future[row:row + 1], alone.future, rtol=0, atol=1e-9)
            torch.testing.assert_close(batched.action[row:row + 1], alone.action, rtol=0, atol=1e-9)


def test_a_cache_with_full_joint_attention_is_a_clear_error():
    cfg = tiny(causal_context=False)
    model = randomized(cfg)
    x = inputs(cfg)
    with pytest.raises(ValueError, match="causal_context"):
        model.encode_context(x["context"])
    with torch.no_grad():
        joint_kv = model(**x, return_context_kv=True).context_cache
    causal = randomized(tiny(causal_context=True))
    with pytest.raises(ValueError, match="full-joint"):
        causal(**dict(x, context=None), context_cache=joint_kv)


def _grads(model, loss):
    model.zero_grad(set_to_none=True)
    loss.backward()
    return {n: p.grad for n, p in model.named_parameters()}


@pytest.mark.parametrize("causal", [True, False])
def test_scene_loss_does_not_reach_action_stream(causal):
    cfg = tiny(causal_context=causal)
    model = randomized(cfg)
    action_names = {n for n, _ in model.named_parameters() if ".action." in n or n.startswith("action")}
    assert action_names == set(model.action_parameter_names())
    assert any(n.startswith("blocks.0.action.") for n in action_names) and "action_head.linear.weight" in action_names
    x = inputs(cfg)

    grads = _grads(model, model(**x).future.square().mean())
    for name in action_names:
        assert grads[name] is None or bool((grads[name] == 0).all()), name
    assert grads["blocks.0.future.qkv.weight"].abs().sum() > 0

    # The action loss reaches the action stream and, through joint attention, the scene streams.
    grads = _grads(model, model(**x).action.square().mean())
    for name in ("blocks.0.action.qkv.weight", "action_noisy_embed.weight", "action_ego_embed.fc1.weight",
                 "action_history_embed.fc1.weight", "blocks.0.context.qkv.weight", "blocks.0.future.qkv.weight",
                 "scene_projector.weight", "future_latent_embed.weight"):
        assert grads[name] is not None and grads[name].abs().sum() > 0, name


def test_action_only_predictor_has_no_future_tokens_and_runs():
    cfg = tiny(future_stream=False, causal_context=True)
    model = randomized(cfg)
    assert not any(".future." in n or n.startswith("future") for n, _ in model.named_parameters())
    x = inputs(cfg)
    assert "z_t" not in x and "future_cond" not in x
    out = model(**x)
    assert out.future is None and out.action.shape == (2, 8, 3)
    cached = model(None, x["t"], y_t=x["y_t"], history_actions=x["history_actions"], ego_state=x["ego_state"],
                   context_cache=model.encode_context(x["context"]))
    torch.testing.assert_close(cached.action, out.action)


def test_stage1_future_only_and_regression_inputs():
    cfg = tiny(action_stream=False)
    model = randomized(cfg)
    assert model.action_parameter_names() == []
    x = inputs(cfg)
    out = model(**x)
    assert out.action is None and out.future.shape == (2, cfg.num_future_tokens, cfg.target_dim)
    regression = model(**dict(x, z_t=None))  # regression ablation: cond + positions only
    assert regression.future.shape == out.future.shape and not torch.allclose(regression.future, out.future)
    no_z = JointPredictor(tiny(action_stream=False, noisy_future_input=False))
    assert not hasattr(no_z, "future_latent_embed") or no_z.future_latent_embed is None
    with pytest.raises(ValueError, match="future_cond"):
        model(x["context"], x["t"], z_t=x["z_t"])
    with pytest.raises(ValueError, match="z_t"):
        model(**dict(x, z_t=x["z_t"][:, :-1]))


def test_bf16_autocast_forward_and_backward_run():
    cfg = tiny(qk_norm=True)
    model = randomized(cfg)
    x = inputs(cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(**x)
        loss = out.future.float().square().mean() + out.action.float().square().mean()
    loss.backward()
    assert torch.isfinite(loss) and out.future.dtype == torch.bfloat16
    assert model.blocks[0].context.qkv.weight.grad is not None


@pytest.mark.parametrize("causal", [False, True])
def test_paper_default_shapes_on_the_meta_device(causal):
    cfg = PredictorConfig(action_stream=True, causal_context=causal)  # 4 cameras, T'h 2, T'f 4, 16 x 32, D 1024
    assert (cfg.num_context_tokens, cfg.num_future_tokens, cfg.num_action_tokens) == (4096, 8192, 10)
    with torch.device("meta"):
        model = JointPredictor(cfg)
        b = 2
        out = model(torch.empty(b, 4096, 1024), torch.empty(b), future_cond=torch.empty(b, 8192, 1024),
                    z_t=torch.empty(b, 8192, 1024), y_t=torch.empty(b, 8, 3), history_actions=torch.empty(b, 4, 3),
                    ego_state=torch.empty(b, 8))
        if causal:
            cache = model.encode_context(torch.empty(b, 4096, 1024)).expand_seeds(10)
            seeds = model(None, torch.empty(b * 10), future_cond=torch.empty(b * 10, 8192, 1024),
                          z_t=torch.empty(b * 10, 8192, 1024), y_t=torch.empty(b * 10, 8, 3),
                          history_actions=torch.empty(b * 10, 4, 3), ego_state=torch.empty(b * 10, 8),
                          context_cache=cache)
            assert seeds.action.shape == (20, 8, 3)
            assert cache.keys[0].shape == (2, 12, 4096, 64) and len(cache.keys) == 12
    assert out.future.shape == (2, 8192, 1024) and out.action.shape == (2, 8, 3)
    # Three streams x 12 blocks of width 768 plus embeddings and heads (the modulated context stream
    # of full joint attention adds 12 adaLN projections of 768 x 4608, less the last block's MLP).
    n_params = sum(p.numel() for p in model.parameters())
    assert (330e6 < n_params < 350e6) if causal else (365e6 < n_params < 385e6), n_params


@pytest.mark.parametrize("conditioning", ["tokens+modulation", "tokens"])
def test_ego_state_and_history_also_modulate_the_action_stream_by_default(conditioning):
    """With its ego and history tokens made constant, the action output still depends on the ego state
    through the action stream's adaLN vector (the default); with tokens alone it no longer does."""
    cfg = tiny(action_conditioning=conditioning)
    model = randomized(cfg)
    with torch.no_grad():
        for embed in (model.action_ego_embed, model.action_history_embed):
            embed.fc1.weight.zero_()  # the tokens F_s(s) and F_h(Y_1:H) no longer depend on their inputs
    x = inputs(cfg)
    with torch.no_grad():
        a = model(**x).action
        b = model(**dict(x, ego_state=x["ego_state"] + 1.0, history_actions=x["history_actions"] - 1.0)).action
    assert hasattr(model, "action_condition_embed") is (conditioning == "tokens+modulation")
    assert (not torch.allclose(a, b)) is (conditioning == "tokens+modulation")
    assert model.cfg.action_conditioning == conditioning


def test_unknown_action_conditioning_is_a_clear_error():
    with pytest.raises(ValueError, match="action_conditioning"):
        tiny(action_conditioning="adaln")


@pytest.mark.parametrize("causal", [False, True])
def test_activation_checkpointing_of_the_predictor_gives_the_same_gradients(causal):
    plain = randomized(tiny(causal_context=causal))
    recomputed = JointPredictor(tiny(causal_context=causal, activation_checkpointing=True))
    recomputed.load_state_dict(plain.state_dict())
    x = inputs(plain.cfg)
    plain.train(), recomputed.train()
    calls = {"plain": [], "recomputed": []}
    for key, model in (("plain", plain), ("recomputed", recomputed)):
        for module in model.blocks[0].modules():
            module.register_forward_hook(lambda *args, key=key: calls[key].append(1))
    expected = _grads(plain, plain(**x).action.square().mean())
    got = _grads(recomputed, recomputed(**x).action.square().mean())
    assert len(calls["recomputed"]) > len(calls["plain"])  # the block's layers ran again during backward
    for name, grad in expected.items():
        if grad is None:
            assert got[name] is None, name
        else:
            torch.testing.assert_close(got[name], grad, rtol=1e-5, atol=1e-6, msg=name)
