"""Parameter noise, the distance d, eq. (5), and OU action noise."""

from __future__ import annotations

import math

import numpy as np
import torch

from mddpg_cli.networks import StackedMLP
from mddpg_cli.noise import OUNoise, adapt_sigma, distance, perturb


def _actor(obs: int = 3, act: int = 2, hidden: int = 16) -> StackedMLP:
    return StackedMLP(
        [obs, hidden, hidden, act], layer_norm=True, tanh_output=True, final_init=3e-3
    )


def test_perturbation_moves_every_linear_parameter_and_leaves_layernorm_untouched() -> None:
    net = _actor()
    theta = net.init(1, torch.Generator().manual_seed(0))
    tilde = perturb(net, theta, 0.1, torch.Generator().manual_seed(1))
    for layer in net.layers:
        for slot in (layer.weight, layer.bias):
            assert (slot.view(tilde, 1) != slot.view(theta, 1)).all()
        for slot in (layer.norm_gain, layer.norm_bias):
            if slot is not None:
                assert torch.equal(slot.view(tilde, 1), slot.view(theta, 1))


def test_perturbation_noise_has_std_sigma() -> None:
    net = _actor(hidden=256)
    theta = torch.zeros(net.size)
    tilde = perturb(net, theta, 0.3, torch.Generator().manual_seed(0))
    noise = tilde[net.noise_mask()]
    assert abs(float(noise.std()) - 0.3) < 0.005


def test_each_agent_draws_its_own_perturbation_unless_shared() -> None:
    net = _actor()
    theta = net.repeat(net.init(1, torch.Generator().manual_seed(0)), 3)
    own_buffer = perturb(net, theta, 0.1, torch.Generator().manual_seed(1))
    shared_buffer = perturb(net, theta, 0.1, torch.Generator().manual_seed(1), shared=True)
    own, shared = ([net.select(b, [e]) for e in range(3)] for b in (own_buffer, shared_buffer))
    assert not torch.equal(own[0], own[1]) and not torch.equal(own[1], own[2])
    assert torch.equal(shared[0], shared[1]) and torch.equal(shared[1], shared[2])
    assert not torch.equal(shared[0], net.select(theta, [0]))


def test_distance_is_root_mean_square_action_difference() -> None:
    # Zero final weights make pi(s) = tanh(final bias) for every state: d is known by hand.
    net = _actor(act=2)
    theta = net.init(1, torch.Generator().manual_seed(0))
    final = net.layers[-1]
    final.weight.view(theta, 1).zero_()
    tilde = theta.clone()
    final.bias.view(theta, 1).copy_(torch.tensor([[[0.1, -0.2]]]))
    final.bias.view(tilde, 1).copy_(torch.tensor([[[0.5, 0.3]]]))
    states = torch.randn(50, 3, generator=torch.Generator().manual_seed(2))
    expected = math.sqrt(
        ((math.tanh(0.1) - math.tanh(0.5)) ** 2 + (math.tanh(-0.2) - math.tanh(0.3)) ** 2) / 2
    )
    assert math.isclose(distance(net, theta, tilde, states), expected, rel_tol=1e-5)


def test_distance_of_an_actor_to_itself_is_zero() -> None:
    net = _actor()
    theta = net.init(1, torch.Generator().manual_seed(0))
    assert distance(net, theta, theta.clone(), torch.randn(10, 3)) == 0.0


def test_sigma_grows_when_distance_below_delta() -> None:
    assert math.isclose(
        adapt_sigma(0.1, 0.05, delta=0.2, alpha=1.01, sigma_min=1e-3, sigma_max=1.0), 0.101
    )


def test_sigma_shrinks_when_distance_at_or_above_delta() -> None:
    for d in (0.2, 0.5):
        assert math.isclose(
            adapt_sigma(0.1, d, delta=0.2, alpha=1.01, sigma_min=1e-3, sigma_max=1.0), 0.1 / 1.01
        )


def test_sigma_stays_inside_its_clamp() -> None:
    assert adapt_sigma(0.999, 0.0, delta=0.2, alpha=1.01, sigma_min=1e-3, sigma_max=1.0) == 1.0
    assert adapt_sigma(1e-3, 9.0, delta=0.2, alpha=1.01, sigma_min=1e-3, sigma_max=1.0) == 1e-3


def test_ou_noise_is_correlated_and_resets_to_zero() -> None:
    ou = OUNoise(
        2,
        3,
        theta=0.15,
        sigma=0.2,
        dt=1e-2,
        rng=np.random.default_rng(0),
    )
    first = ou.sample().copy()
    second = ou.sample().copy()
    assert first.shape == (2, 3)
    # One step moves the process by about sigma * sqrt(dt) = 0.02, not by its full scale.
    assert float(np.abs(second - first).max()) < 0.1
    assert not np.array_equal(first[0], first[1])  # each agent has its own process
    ou.reset()
    assert not ou.state.any()


def test_ou_noise_stationary_std_matches_theory() -> None:
    ou = OUNoise(
        1,
        2000,
        theta=0.15,
        sigma=0.2,
        dt=1e-2,
        rng=np.random.default_rng(0),
    )
    for _ in range(3000):
        ou.sample()
    expected = 0.2 * math.sqrt(1e-2 / (1 - (1 - 0.15 * 1e-2) ** 2))
    assert abs(float(ou.state.std()) - expected) / expected < 0.1
