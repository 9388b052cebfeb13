"""The stacked MLP: E = 1 is `nn.Linear` layers; E = N is N independent networks."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import Tensor, nn

from mddpg_cli import networks
from mddpg_cli.networks import StackedMLP, Tape
from tests.reference import flat_from_mlp, mlp_from_stack


def _actor() -> StackedMLP:
    return StackedMLP([5, 16, 16, 3], layer_norm=True, tanh_output=True, final_init=3e-3)


def test_stack_of_one_equals_nn_linear_layers() -> None:
    stack = _actor()
    params = stack.init(1, torch.Generator().manual_seed(0))
    params += 0.1 * torch.randn_like(params)  # LayerNorm gains away from 1
    module = mlp_from_stack(stack, params)
    x = torch.randn(1, 64, 5)
    torch.testing.assert_close(stack(params, x), module(x[0])[None], rtol=1e-6, atol=1e-6)


def test_stack_of_three_equals_three_separate_networks() -> None:
    stack = _actor()
    params = stack.init(3, torch.Generator().manual_seed(0))
    x = torch.randn(3, 8, 5)
    together = stack(params, x)
    for e in range(3):
        own = mlp_from_stack(stack, stack.select(params, [e]))
        torch.testing.assert_close(together[e], own(x[e]))


def test_critic_without_layer_norm_has_no_norm_parameters() -> None:
    critic = StackedMLP([8, 16, 16, 1], layer_norm=False, tanh_output=False, final_init=3e-3)
    assert all(layer.norm_gain is None for layer in critic.layers)
    assert critic.size == 8 * 16 + 16 + 16 * 16 + 16 + 16 + 1
    assert bool(critic.noise_mask().all())


def test_actor_has_layer_norm_after_each_hidden_layer_only() -> None:
    stack = _actor()
    assert [layer.norm_gain is not None for layer in stack.layers] == [True, True, False]


def test_final_layer_starts_small_and_hidden_layers_like_nn_linear() -> None:
    stack = _actor()
    params = stack.init(1, torch.Generator().manual_seed(0))
    final, first = stack.layers[-1], stack.layers[0]
    assert float(final.weight.view(params, 1).abs().max()) <= 3e-3
    assert float(first.weight.view(params, 1).abs().max()) <= 1 / 5**0.5
    assert float(first.weight.view(params, 1).abs().max()) > 0.3  # not the small final range


def _rows(stack: StackedMLP, params: Tensor) -> Tensor:
    """`[E, P]`: row e is member e's parameters as a one-member buffer."""
    return torch.stack([stack.select(params, [e]) for e in range(stack.members(params))])


def test_members_are_drawn_independently() -> None:
    rows = _rows(_actor(), _actor().init(2, torch.Generator().manual_seed(0)))
    assert not torch.equal(rows[0], rows[1])


def test_selecting_repeating_and_rows_round_trip() -> None:
    stack = _actor()
    params = stack.init(3, torch.Generator().manual_seed(0))
    rows = _rows(stack, params)
    assert torch.equal(stack.from_rows(rows), params)
    assert torch.equal(_rows(stack, stack.select(params, [2, 0])), rows[[2, 0]])
    assert torch.equal(_rows(stack, stack.repeat(stack.select(params, [1]), 3)), rows[[1, 1, 1]])
    stack.broadcast(params, 2)
    assert torch.equal(_rows(stack, params), rows[[2, 2, 2]])


def _gradient_row(stack: StackedMLP, module: nn.Sequential) -> Tensor:
    """The one-member buffer holding the `.grad` of each of `module`'s parameters."""
    grads = copy.deepcopy(module)
    for p, g in zip(grads.parameters(), module.parameters(), strict=True):
        assert g.grad is not None
        p.data = g.grad
    return flat_from_mlp(stack, grads)


@pytest.mark.parametrize("layer_norm", [True, False], ids=["LayerNorm", "plain"])
def test_backward_equals_autograd_through_nn_linear_layers(threads: int, layer_norm: bool) -> None:
    """Weight gradients from the first rows only, input gradient of the other rows."""
    stack = StackedMLP([5, 64, 64, 3], layer_norm=layer_norm, tanh_output=True, final_init=0.5)
    params = stack.init(3, torch.Generator().manual_seed(0))
    params += 0.1 * torch.randn_like(params)  # LayerNorm gains away from 1
    x, upstream = torch.randn(3, 128, 5), torch.randn(3, 128, 3)
    tape = Tape()
    out = stack(params, x, tape)
    grads = torch.empty_like(params)
    dx = stack.backward(
        params,
        tape,
        upstream,
        stack.split(grads),
        weight_rows=slice(0, 64),
        input_grad=(slice(64, None), slice(2, None)),
    )
    assert dx is not None
    rows = _rows(stack, params)
    for e in range(3):
        module = mlp_from_stack(stack, rows[e])
        xe = x[e].clone().requires_grad_(True)
        ye = module(xe)
        torch.testing.assert_close(out[e], ye, rtol=1e-5, atol=1e-6)
        (ye[:64] * upstream[e, :64]).sum().backward(
            inputs=list(module.parameters()), retain_graph=True
        )
        (ye[64:] * upstream[e, 64:]).sum().backward(inputs=[xe])
        assert xe.grad is not None
        torch.testing.assert_close(_rows(stack, grads)[e], _gradient_row(stack, module))
        torch.testing.assert_close(dx[e], xe.grad[64:, 2:])


def _bf16_products(x: Tensor, weight: Tensor, bias: Tensor, grad: Tensor) -> list[Tensor]:
    """A layer's three products (in the operands' precision): forward, weight gradient,
    input gradient."""
    weight_grad = torch.empty_like(weight)
    networks.linear_weight_grad(x, grad, weight_grad)
    return [networks.linear(x, weight, bias), weight_grad, networks.linear_input_grad(grad, weight)]


@pytest.mark.parametrize(
    ("members", "rows", "fan_in", "fan_out"),
    [(3, 256, 256, 256), (2, 64, 17, 64), (3, 256, 256, 6), (1, 8, 64, 256)],  # acting: 8 rows
)
def test_bf16_products_computed_in_fp32_agree_with_torchs_bf16_kernels(
    monkeypatch: pytest.MonkeyPatch,
    threads: int,
    members: int,
    rows: int,
    fan_in: int,
    fan_out: int,
) -> None:
    g = torch.Generator().manual_seed(0)

    def bf16(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g).to(torch.bfloat16)

    x, weight, bias = (
        bf16(members, rows, fan_in),
        bf16(members, fan_in, fan_out),
        bf16(members, 1, fan_out),
    )
    grad = bf16(members, rows, fan_out)
    monkeypatch.setattr(networks, "CPU_BF16_KERNELS", False)
    assert networks.emulated(x)
    in_fp32 = _bf16_products(x, weight, bias, grad)
    # each the fp32 product of the same operands, rounded to bf16 once
    rounded = [
        p.to(torch.bfloat16)
        for p in _bf16_products(x.float(), weight.float(), bias.float(), grad.float())
    ]
    for ours, once in zip(in_fp32, rounded, strict=True):
        assert torch.equal(ours, once)
    monkeypatch.setattr(networks, "CPU_BF16_KERNELS", True)
    assert not networks.emulated(x)
    kernels = _bf16_products(x, weight, bias, grad)
    for ours, theirs in zip(in_fp32, kernels, strict=True):
        assert ours.dtype == theirs.dtype == torch.bfloat16
        assert float((ours != theirs).float().mean()) < 0.002  # a few entries differ,
        assert float(_bf16_steps(ours, theirs).max()) <= 2.0  # by a rounding step or two


def _bf16_steps(a: Tensor, b: Tensor) -> Tensor:
    """|a - b| in bf16 rounding steps (8 bits of precision) of the larger of the two."""
    a, b = a.double(), b.double()
    exponent = torch.frexp(torch.maximum(a.abs(), b.abs())).exponent
    return (a - b).abs() / torch.pow(2.0, (exponent - 8).double())


def test_only_bf16_tensors_on_a_cpu_without_bf16_kernels_compute_in_fp32(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(networks, "CPU_BF16_KERNELS", False)
    assert networks.emulated(torch.ones(2, dtype=torch.bfloat16))
    assert not networks.emulated(torch.ones(2))
    assert not networks.emulated(torch.ones(2, dtype=torch.bfloat16, device="meta"))  # not a CPU
    monkeypatch.setattr(networks, "CPU_BF16_KERNELS", True)
    assert not networks.emulated(torch.ones(2, dtype=torch.bfloat16))
