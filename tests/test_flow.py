from __future__ import annotations

import pytest
import torch

from navsim_wajepa.model.flow import (
    euler_sample,
    interpolate,
    make_noise,
    sample_flow_time,
    seed_generators,
    x_to_velocity,
)


def test_interpolation_is_noise_at_t0_clean_at_t1_and_broadcasts_per_sample():
    gen = torch.Generator().manual_seed(0)
    clean = torch.randn(3, 5, 4, generator=gen)
    noise = torch.randn(3, 5, 4, generator=gen)
    t = torch.tensor([0.0, 1.0, 0.25])
    z = interpolate(clean, noise, t)
    torch.testing.assert_close(z[0], noise[0])
    torch.testing.assert_close(z[1], clean[1])
    torch.testing.assert_close(z[2], 0.75 * noise[2] + 0.25 * clean[2])
    with pytest.raises(ValueError, match="shape"):
        interpolate(clean, noise, torch.zeros(2))


def test_velocity_conversion_gives_the_straight_path_velocity_and_clamps_near_t1():
    gen = torch.Generator().manual_seed(1)
    clean = torch.randn(4, 6, generator=gen)
    noise = torch.randn(4, 6, generator=gen)
    t = torch.tensor([0.0, 0.3, 0.6, 0.9])
    v = x_to_velocity(clean, interpolate(clean, noise, t), t, t_eps=0.05)
    torch.testing.assert_close(v, clean - noise, rtol=1e-5, atol=1e-5)
    # Near t = 1 the denominator is clamped to t_eps.
    t1 = torch.full((4,), 0.99)
    z1 = interpolate(clean, noise, t1)
    torch.testing.assert_close(x_to_velocity(clean, z1, t1, t_eps=0.05), (clean - z1) / 0.05)


def test_euler_sampler_recovers_a_known_linear_path_exactly_for_several_variables():
    # Deterministic coupling x = a * eps + b: the true x-prediction from z_t is known in closed form.
    gen = torch.Generator().manual_seed(2)
    eps = {"future": torch.randn(2, 3, 4, generator=gen, dtype=torch.float64),
           "action": torch.randn(2, 8, 3, generator=gen, dtype=torch.float64)}
    a = {"future": 0.5, "action": -2.0}
    b = {"future": torch.randn(3, 4, generator=gen, dtype=torch.float64),
         "action": torch.randn(8, 3, generator=gen, dtype=torch.float64)}
    seen_t = []

    def true_x_prediction(state, t):
        seen_t.append(t.clone())
        out = {}
        for key, z in state.items():
            tb = t.to(z.dtype).view(-1, 1, 1)
            noise = (z - tb * b[key]) / ((1 - tb) + tb * a[key])
            out[key] = a[key] * noise + b[key]
        return out

    final, trajectory = euler_sample(true_x_prediction, eps, num_steps=4, return_trajectory=True)
    for key in eps:
        clean = a[key] * eps[key] + b[key]
        torch.testing.assert_close(final[key], clean, rtol=0, atol=1e-12)
        for step, state in enumerate(trajectory):  # every Euler state lies on the straight path
            t = torch.full((2,), step / 4, dtype=torch.float64)
            torch.testing.assert_close(state[key], interpolate(clean, eps[key], t), rtol=0, atol=1e-12)
    assert [float(t[0]) for t in seen_t] == [0.0, 0.25, 0.5, 0.75]
    assert all(t.shape == (2,) for t in seen_t)


def test_euler_sampler_keeps_tuple_and_tensor_structures():
    noise = torch.zeros(2, 3)
    target = torch.ones(2, 3)
    out = euler_sample(lambda z, t: target, noise, num_steps=3)
    assert isinstance(out, torch.Tensor)
    torch.testing.assert_close(out, target)
    out_tuple = euler_sample(lambda zs, t: (target, 2 * target), (noise, noise), num_steps=2)
    assert isinstance(out_tuple, tuple) and len(out_tuple) == 2
    torch.testing.assert_close(out_tuple[1], 2 * target)
    with pytest.raises(ValueError, match="num_steps"):
        euler_sample(lambda z, t: z, noise, num_steps=0)


def test_a_seed_gives_the_same_noise_alone_or_inside_a_batch_in_any_order():
    shape = (5, 3)
    batch = make_noise(shape, seed_generators([3, 7, 11]), "cpu", torch.float32)
    alone = make_noise(shape, seed_generators([7]), "cpu", torch.float32)
    reordered = make_noise(shape, seed_generators([11, 7]), "cpu", torch.float32)
    assert batch.shape == (3, 5, 3)
    torch.testing.assert_close(batch[1], alone[0], rtol=0, atol=0)
    torch.testing.assert_close(batch[1], reordered[1], rtol=0, atol=0)
    torch.testing.assert_close(batch[2], reordered[0], rtol=0, atol=0)
    assert not torch.equal(batch[0], batch[1])
    # A second variable drawn after the first stays reproducible per seed.
    gens_batch, gens_alone = seed_generators([3, 7]), seed_generators([7])
    make_noise(shape, gens_batch), make_noise(shape, gens_alone)
    torch.testing.assert_close(make_noise((8, 3), gens_batch)[1], make_noise((8, 3), gens_alone)[0], rtol=0, atol=0)
    assert make_noise(shape, seed_generators([1]), dtype=torch.bfloat16).dtype == torch.bfloat16


@pytest.mark.parametrize("mode", ["logit_normal", "uniform"])
def test_flow_times_are_inside_the_open_unit_interval_and_reproducible(mode):
    t = sample_flow_time(4096, "cpu", mode=mode, generator=torch.Generator().manual_seed(0))
    again = sample_flow_time(4096, "cpu", mode=mode, generator=torch.Generator().manual_seed(0))
    assert t.shape == (4096,) and t.dtype == torch.float32
    assert bool((t > 0).all()) and bool((t < 1).all())
    torch.testing.assert_close(t, again, rtol=0, atol=0)
    assert abs(float(t.median()) - 0.5) < 0.05  # both are symmetric around 1/2 with these parameters
    if mode == "logit_normal":  # concentrated in the middle compared to uniform
        assert float(((t > 0.25) & (t < 0.75)).float().mean()) > 0.6
    # An extreme logit-normal mean still stays strictly inside (0, 1).
    extreme = sample_flow_time(64, "cpu", mean=40.0, generator=torch.Generator().manual_seed(0))
    assert bool((extreme < 1).all())
    with pytest.raises(ValueError, match="mode"):
        sample_flow_time(2, "cpu", mode="beta")
