"""Stacked MLPs: E networks of one shape as one batch (DESIGN.md section 2).

A network here is a pure function of a flat parameter tensor `[E, P]`: row e holds
every weight, bias and LayerNorm gain of member e. Each linear layer is one
batched matmul over the agent dimension (`baddbmm` with weights `[E, in, out]`),
so E agents cost one GEMM per layer. Keeping the parameters flat makes the
population's bookkeeping one tensor operation each: perturbation (with a mask
that skips LayerNorm), Adam, soft target updates, selecting and broadcasting an
agent.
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
    """Where one parameter tensor of one member lives inside the flat row."""

    start: int
    shape: tuple[int, ...]

    @property
    def stop(self) -> int:
        return self.start + math.prod(self.shape)

    def view(self, params: Tensor) -> Tensor:
        """The `[E, *shape]` view of this slot in `params` `[E, P]` (no copy)."""
        return params[:, self.start : self.stop].view(params.shape[0], *self.shape)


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
            offset = s.stop
            return s

        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            hidden = i < len(sizes) - 2
            norm = layer_norm and hidden
            self.layers.append(
                Layer(
                    weight=slot(n_in, n_out),
                    bias=slot(1, n_out),
                    norm_gain=slot(1, n_out) if norm else None,
                    norm_bias=slot(1, n_out) if norm else None,
                )
            )
        self.size = offset

    def noise_mask(self, device: torch.device | str = "cpu") -> Tensor:
        """`[P]` bool: True on linear weights and biases, False on LayerNorm."""
        mask = torch.zeros(self.size, dtype=torch.bool, device=device)
        for layer in self.layers:
            mask[layer.weight.start : layer.weight.stop] = True
            mask[layer.bias.start : layer.bias.stop] = True
        return mask

    def init(self, members: int, generator: torch.Generator) -> Tensor:
        """Fresh parameters `[members, P]` on the CPU, each member drawn independently."""
        params = torch.empty(members, self.size)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            n_in = layer.weight.shape[0]
            bound = self.final_init if i == last else 1.0 / math.sqrt(n_in)
            for s in (layer.weight, layer.bias):
                s.view(params).uniform_(-bound, bound, generator=generator)
            if layer.norm_gain is not None and layer.norm_bias is not None:
                layer.norm_gain.view(params).fill_(1.0)
                layer.norm_bias.view(params).fill_(0.0)
        return params

    def __call__(self, params: Tensor, x: Tensor) -> Tensor:
        """Forward `x` `[E, B, in]` through member e's parameters -> `[E, B, out]`."""
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = torch.baddbmm(layer.bias.view(params), x, layer.weight.view(params))
            if i == last:
                break
            if layer.norm_gain is not None and layer.norm_bias is not None:
                x = F.layer_norm(x, (x.shape[-1],))
                x = torch.addcmul(layer.norm_bias.view(params), x, layer.norm_gain.view(params))
            x = F.relu(x)
        return torch.tanh(x) if self.tanh_output else x
