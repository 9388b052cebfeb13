"""Stacked MLPs: E networks of one shape as one batch.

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

Training does not use autograd: a forward pass with a `Tape` keeps its activations,
and `backward` writes the parameter gradients straight into a buffer laid out like
the parameters (which Adam then steps whole) and returns only the input gradient
asked for. The tests hold both against `nn.Linear` layers and autograd.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor


@dataclass(frozen=True)
class Slot:
    """One parameter tensor of the network: `shape` per member, at `start` per member."""

    start: int
    shape: tuple[int, ...]
    size: int = field(init=False)  # elements per member

    def __post_init__(self) -> None:
        object.__setattr__(self, "size", math.prod(self.shape))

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

    def broadcast(self, params: Tensor, member: int, targets: range | None = None) -> None:
        """Copy member `member` over the members `targets` (default: all), in place."""
        members = self.members(params)
        span = slice(None) if targets is None else slice(targets.start, targets.stop)
        for s in self.slots:
            block = s.view(params, members)[span]
            block.copy_(s.view(params, members)[member].clone().expand_as(block))

    def assign(self, params: Tensor, first: int, values: Tensor) -> None:
        """Overwrite members `first, first + 1, ...` with the members of buffer `values`."""
        members, count = self.members(params), self.members(values)
        for s in self.slots:
            s.view(params, members)[first : first + count].copy_(s.view(values, count))

    def from_rows(self, rows: Tensor) -> Tensor:
        """The buffer of the members given as rows `[E, P]`: row e is member e's
        parameters in order (its one-member layout)."""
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
        """The `[E, *shape]` view of every slot, in order (no copies)."""
        members = self.members(params)
        chunks = params.split([members * s.size for s in self.slots])
        return [c.view(members, *s.shape) for c, s in zip(chunks, self.slots, strict=True)]

    # ------------------------------------------------------------ forward
    def __call__(
        self, params: Tensor | list[Tensor], x: Tensor, tape: Tape | None = None
    ) -> Tensor:
        """Forward `x` `[E, B, in]` through member e's parameters -> `[E, B, out]`.

        `params` is a buffer or its `split`. With a `tape`, the pass records what
        `backward` needs.
        """
        parts = self._parts(params)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            weight = parts[layer.weight]
            x = x.to(weight.dtype)  # each layer computes in its parameters' precision
            if tape is not None:
                tape.inputs.append(x)
            z = linear(x, weight, parts[layer.bias])
            if i == last:
                break
            if layer.norm_gain is not None and layer.norm_bias is not None:
                normed, mean, rstd = torch.native_layer_norm(z, (z.shape[-1],), None, None, LN_EPS)
                if tape is not None:
                    tape.norms.append((z, normed, mean, rstd))
                z = torch.addcmul(parts[layer.norm_bias], normed, parts[layer.norm_gain])
            x = z.clamp_min_(0.0)  # ReLU, in place on a fresh tensor
            if tape is not None:
                tape.hidden.append(x)
        y = torch.tanh(z) if self.tanh_output else z
        if tape is not None:
            tape.output = y
        return y

    def backward(
        self,
        params: Tensor | list[Tensor],
        tape: Tape,
        grad: Tensor,
        grads: list[Tensor],
        weight_rows: slice = slice(None),
        input_grad: tuple[slice, slice] | None = None,
    ) -> Tensor | None:
        """Backpropagate `grad` = dL/d(output) `[E, B, out]` through a taped forward pass.

        Writes dL/d(parameters) into `grads` (a `split` of a buffer shaped like the
        parameters), counting only the batch rows `weight_rows`. Returns dL/d(input)
        at `input_grad = (rows, columns)` of the input, or None. Rows outside
        `weight_rows` still carry their gradient down to the input: that is how one
        pass serves the critic loss (weights) and the actor loss (action only).
        """
        parts, out = self._parts(params), dict(zip(self.slots, grads, strict=True))
        if self.tanh_output:
            grad = grad * (1.0 - tape.output * tape.output)
        norms = iter(reversed(tape.norms))
        for i in reversed(range(len(self.layers))):
            layer, x = self.layers[i], tape.inputs[i]
            weight = parts[layer.weight]
            grad = grad.to(weight.dtype)
            if i < len(self.layers) - 1:
                grad = torch.ops.aten.threshold_backward(grad, tape.hidden[i], 0.0)  # ReLU
                if layer.norm_gain is not None and layer.norm_bias is not None:
                    z, normed, mean, rstd = next(norms)
                    g = grad[:, weight_rows]
                    torch.sum(g * normed[:, weight_rows], 1, keepdim=True, out=out[layer.norm_gain])
                    torch.sum(g, 1, keepdim=True, out=out[layer.norm_bias])
                    grad = torch.ops.aten.native_layer_norm_backward(
                        grad * parts[layer.norm_gain],
                        z,
                        (z.shape[-1],),
                        mean,
                        rstd,
                        None,
                        None,
                        [True, False, False],
                    )[0]
            linear_weight_grad(x[:, weight_rows], grad[:, weight_rows], out[layer.weight])
            torch.sum(grad[:, weight_rows], 1, keepdim=True, out=out[layer.bias])
            if i > 0:  # in the precision of the layer below
                below = tape.hidden[i - 1].dtype
                grad = linear_input_grad(grad.to(below), weight.to(below))
            elif input_grad is not None:
                rows, cols = input_grad
                return linear_input_grad(grad[:, rows], weight[:, cols])
        return None

    def lowered(self, views: list[Tensor], dtype: torch.dtype) -> list[Tensor]:
        """The per-layer `views` with the hidden layers' parameters cast to `dtype` (the
        same tensors where they have it already); the output layer keeps its precision,
        so Q-values and TD errors stay fp32."""
        output = {self.layers[-1].weight, self.layers[-1].bias}
        return [v if s in output else v.to(dtype) for v, s in zip(views, self.slots, strict=True)]

    def _parts(self, params: Tensor | list[Tensor]) -> dict[Slot, Tensor]:
        views = params if isinstance(params, list) else self.split(params)
        return dict(zip(self.slots, views, strict=True))


LN_EPS = 1e-5  # F.layer_norm's default
SKINNY = 8  # output widths up to this are computed as transposed products,
SKINNY_ROWS = 64  # for batches of at least this many rows (a few rows: plain products)


@dataclass
class Tape:
    """What a forward pass keeps for its backward pass."""

    inputs: list[Tensor] = field(default_factory=list)  # each linear layer's input
    hidden: list[Tensor] = field(default_factory=list)  # hidden layers' outputs (after ReLU)
    norms: list[tuple[Tensor, Tensor, Tensor, Tensor]] = field(
        default_factory=list
    )  # LayerNorm's input, normalised output, mean and 1/std
    output: Tensor = field(default_factory=lambda: torch.empty(0))


# Whether torch multiplies bf16 matrices on this CPU with oneDNN's kernels (CPUs with
# AVX-512 or AMX). Without them (AVX2 only) its bf16 GEMMs are 8-90x slower than fp32
# ones (measured on an AMD EPYC, 256-wide layers; a whole update 8-25x, bench_bf16.py),
# so there a bf16 product is computed as the fp32 product of the same bf16 operands,
# rounded to bf16 once: the arithmetic of bf16 units (bf16 operands, fp32 sums, a bf16
# result) at about fp32 speed (compiled: see `population._compile`). It differs
# from torch's own slow GEMMs in about 1 entry of 10,000, by a rounding step or two
# (fp32 sums in another order), tested. (A one-output product, only ever fp32 here,
# would differ more: torch's bf16 path rounds each of its terms.)
CPU_BF16_KERNELS = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def native_bf16(device: torch.device) -> bool:
    """Whether bf16 matrix products on `device` run on torch's bf16 kernels (any device
    but a CPU, or a CPU with AVX-512 or AMX); elsewhere they are computed in fp32."""
    return device.type != "cpu" or CPU_BF16_KERNELS


def emulated(x: Tensor) -> bool:
    """Whether `x`'s bf16 products are computed in fp32 (see `CPU_BF16_KERNELS`)."""
    return x.dtype == torch.bfloat16 and not native_bf16(x.device)


def linear(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """`x @ weight + bias` for every member: `[E, B, in] @ [E, in, out] + [E, 1, out]`.

    A single output (the critic's Q) is a dot product per row. Another skinny output
    (the actor's action) of a large batch is computed as its transpose `weight^T x^T`,
    which the GEMM kernels run several times faster; the result is a transposed view;
    a few rows (acting) go through plain products. Both choices keep the results
    independent of the number of members E (GEMM kernels for one output column, or one
    row, vary with E): an agent computes alike alone and in a pack of any size. Members that would
    split unevenly over the threads (E = 3 on 2) go one `addmm` each, every one using
    all threads.
    """
    if emulated(x):
        return linear(x.float(), weight.float(), bias.float()).to(x.dtype)
    if weight.shape[-1] == 1:  # a dot product per row; GEMM kernels for it vary with E
        return (x * weight.transpose(1, 2)).sum(-1, keepdim=True) + bias
    if weight.shape[-1] <= SKINNY and x.shape[1] >= SKINNY_ROWS:
        return torch.baddbmm(
            bias.transpose(1, 2), weight.transpose(1, 2), x.transpose(1, 2)
        ).transpose(1, 2)
    if _per_member(x, weight):
        out = x.new_empty(x.shape[0], x.shape[1], weight.shape[-1])
        for e in range(x.shape[0]):
            torch.addmm(bias[e], x[e], weight[e], out=out[e])
        return out
    return torch.baddbmm(bias, x, weight)


def linear_weight_grad(x: Tensor, grad: Tensor, out: Tensor) -> None:
    """dL/d(weight) = x^T grad `[E, in, out]`, written into `out`."""
    if emulated(x):
        out32 = torch.empty_like(out, dtype=torch.float32)
        linear_weight_grad(x.float(), grad.float(), out32)
        out.copy_(out32)
        return
    if out.shape[-1] <= SKINNY:  # as its transpose grad^T x, like the forward pass
        out.copy_(torch.bmm(grad.transpose(1, 2).contiguous(), x).transpose(1, 2))
    elif _per_member(x, out):
        for e in range(x.shape[0]):
            torch.mm(x[e].T, grad[e], out=out[e])
    else:
        torch.bmm(x.transpose(1, 2), grad, out=out)


def linear_input_grad(grad: Tensor, weight: Tensor) -> Tensor:
    """dL/d(x) = grad weight^T `[E, B, in]`."""
    if emulated(grad):
        return linear_input_grad(grad.float(), weight.float()).to(grad.dtype)
    if weight.shape[-1] == 1:  # an outer product
        return grad * weight.transpose(1, 2)
    if _per_member(grad, weight):
        out = grad.new_empty(grad.shape[0], grad.shape[1], weight.shape[1])
        for e in range(grad.shape[0]):
            torch.mm(grad[e], weight[e].T, out=out[e])
        return out
    return torch.bmm(grad, weight.transpose(1, 2))


def _per_member(x: Tensor, weight: Tensor) -> bool:
    """Whether to run one GEMM per member of `x` `[E, B, in]`.

    Only in fp32 on the CPU, where torch's batched GEMM splits the batch over the
    threads (3 members over 2 threads leave one idle half the time), and only where
    each member's product is big enough to use every thread. bf16 batched GEMMs
    (oneDNN) split within products and run best as one batch; so does CUDA.
    """
    if x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    uneven = x.shape[0] % _threads() != 0
    return uneven and min(x.shape[1], *weight.shape[1:]) >= 64


def _threads() -> int:
    """torch's CPU threads; a constant to the compiled update (see `threads_constant`)."""
    return torch.get_num_threads()


def threads_constant() -> None:
    """Make `_threads` a constant to torch.compile (a pack that sets other threads
    compiles again). Done when an update is first compiled, not at import: the
    decorator imports torch's compiler, 1.4 s that an eager run need not wait for."""
    torch.compiler.assume_constant_result(_threads)  # marks the function itself
