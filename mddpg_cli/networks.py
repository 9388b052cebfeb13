"""Stacked MLPs: E networks of one shape as one batch (DESIGN.md section 2).

A network here is a pure function of one flat parameter buffer holding every
weight, bias and LayerNorm gain of all E members, laid out layer by layer: the
first layer's weights of all members `[E, in, out]`, then their biases, and so
on. Each layer's tensor is therefore one contiguous `[E, ...]` block, and each
linear layer is one batched matmul over the agent dimension (`baddbmm`), so E
agents cost one GEMM per layer. Whole-population bookkeeping is one tensor
operation on the buffer: perturbation (with a mask that skips LayerNorm), Adam,
soft target updates. Per-agent operations (select, broadcast) go slot by slot.

For one member (E = 1) the layout is simply that member's parameters in order:
that is the row stored in the database for `replay`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class Slot:
    """One parameter tensor of the network: `shape` per member, at `start` per member."""

    start: int
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def view(self, params: Tensor, members: int) -> Tensor:
        """The `[E, *shape]` block of this slot in the flat buffer of E members (no copy)."""
        return params[members * self.start : members * (self.start + self.size)].view(
            members, *self.shape
        )


@dataclass(frozen=True)
class Layer:
    weight: Slot  # [in, out]
    bias: Slot  # [1, out]
    norm_gain: Slot | None  # [1, out]: LayerNorm after a hidden layer
    norm_bias: Slot | None


class StackedMLP:
    """in -> hidden -> hidden -> out, ReLU, optional LayerNorm on hidden layers.

    `tanh_output` squashes the output to [-1, 1] (the actor). Final-layer weights
    and biases start uniform in +-`final_init` as in the DDPG paper; the other
    linear layers start as `nn.Linear` does.
    """

    def __init__(
        self, sizes: list[int], *, layer_norm: bool, tanh_output: bool, final_init: float
    ) -> None:
        self.sizes = sizes
        self.tanh_output = tanh_output
        self.final_init = final_init
        self.layers: list[Layer] = []
        offset = 0

        def slot(*shape: int) -> Slot:
            nonlocal offset
            s = Slot(offset, shape)
            offset += s.size
            return s

        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            norm = layer_norm and i < len(sizes) - 2
            self.layers.append(
                Layer(
                    weight=slot(n_in, n_out),
                    bias=slot(1, n_out),
                    norm_gain=slot(1, n_out) if norm else None,
                    norm_bias=slot(1, n_out) if norm else None,
                )
            )
        self.slots = [
            s
            for layer in self.layers
            for s in (layer.weight, layer.bias, layer.norm_gain, layer.norm_bias)
            if s
        ]
        self.size = offset  # parameters per member

    def members(self, params: Tensor) -> int:
        return params.numel() // self.size

    # ------------------------------------------------------------ building
    def init(self, members: int, generator: torch.Generator) -> Tensor:
        """Fresh parameters of `members` networks on the CPU, each drawn independently."""
        params = torch.empty(members * self.size)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            bound = self.final_init if i == last else 1.0 / math.sqrt(layer.weight.shape[0])
            for s in (layer.weight, layer.bias):
                s.view(params, members).uniform_(-bound, bound, generator=generator)
            if layer.norm_gain is not None and layer.norm_bias is not None:
                layer.norm_gain.view(params, members).fill_(1.0)
                layer.norm_bias.view(params, members).fill_(0.0)
        return params

    def noise_mask(self, members: int = 1, device: torch.device | str = "cpu") -> Tensor:
        """Bool like the buffer: True on linear weights and biases, False on LayerNorm."""
        mask = torch.zeros(members * self.size, dtype=torch.bool, device=device)
        for layer in self.layers:
            for s in (layer.weight, layer.bias):
                s.view(mask, members).fill_(True)
        return mask

    # ------------------------------------------------------------ members
    def select(self, params: Tensor, index: Tensor | list[int]) -> Tensor:
        """A new buffer with the members at `index` (in that order)."""
        members = self.members(params)
        idx = torch.as_tensor(index, device=params.device)
        return torch.cat(
            [s.view(params, members).index_select(0, idx).reshape(-1) for s in self.slots]
        )

    def repeat(self, params: Tensor, members: int) -> Tensor:
        """`members` copies of a one-member buffer."""
        return torch.cat(
            [s.view(params, 1).expand(members, *s.shape).reshape(-1) for s in self.slots]
        )

    def broadcast(self, params: Tensor, member: int) -> None:
        """Copy member `member` over every member, in place."""
        members = self.members(params)
        for s in self.slots:
            block = s.view(params, members)
            block.copy_(block[member].clone().expand_as(block))

    def rows(self, params: Tensor) -> Tensor:
        """`[E, P]`: member e's parameters in order (its one-member layout) in row e."""
        members = self.members(params)
        return torch.cat([s.view(params, members).reshape(members, -1) for s in self.slots], dim=1)

    def from_rows(self, rows: Tensor) -> Tensor:
        """The buffer of the members given as rows `[E, P]` (inverse of `rows`)."""
        members = rows.shape[0]
        return (
            torch.cat([rows[:, s.start : s.start + s.size].reshape(-1) for s in self.slots])
            if members > 1
            else rows.reshape(-1).clone()
        )

    def member_views(self, params: Tensor, members: list[int]) -> list[Tensor]:
        """Views of every slot of each listed member (for fused per-agent updates)."""
        e = self.members(params)
        return [s.view(params, e)[m] for m in members for s in self.slots]

    def split(self, params: Tensor) -> list[Tensor]:
        """The `[E, *shape]` view of every slot, in order (for per-slot leaves and lists)."""
        members = self.members(params)
        return [s.view(params, members) for s in self.slots]

    # ------------------------------------------------------------ forward
    def __call__(self, params: Tensor | list[Tensor], x: Tensor) -> Tensor:
        """Forward `x` `[E, B, in]` through member e's parameters -> `[E, B, out]`.

        `params` is a buffer, or its `split` (e.g. per-slot leaves whose gradients
        then land slot by slot, with no full-size zero fill).
        """
        parts = dict(
            zip(self.slots, params if isinstance(params, list) else self.split(params), strict=True)
        )
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            weight = parts[layer.weight]  # [E, in, out]
            bias = parts[layer.bias]  # [E, 1, out]
            x = torch.baddbmm(bias, x, weight)
            if i == last:
                break
            if layer.norm_gain is not None and layer.norm_bias is not None:
                x = F.layer_norm(x, (x.shape[-1],))
                x = torch.addcmul(parts[layer.norm_bias], x, parts[layer.norm_gain])
            x = F.relu(x)
        return torch.tanh(x) if self.tanh_output else x
