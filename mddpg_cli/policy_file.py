"""A stored actor as a file other programs run: TorchScript (`.pt`) or ONNX (`.onnx`).

The database keeps each actor as one raw float32 row in the layout of `StackedMLP`
(one member). Here it becomes a plain `nn.Module` of the same function, obs ->
hidden -> hidden -> act with LayerNorm and ReLU after each hidden layer and a tanh
output, followed by the rescaling of `EnvInfo.to_env`, so the file maps an env
observation straight to an env action. TorchScript loads with `torch.jit.load` and
ONNX with any ONNX runtime: neither needs mddpg.
"""

# No `from __future__ import annotations`: TorchScript reads `EnvActor`'s attribute
# annotations as types, not strings.
import contextlib
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from mddpg_cli.errors import MddpgError
from mddpg_cli.models import Policy
from mddpg_cli.networks import LN_EPS
from mddpg_cli.playback import actor_from_policy

SUFFIXES = (".pt", ".onnx")
ONNX_PACKAGES = "pip install 'mddpg[onnx]' (onnx and onnxscript)"


class EnvActor(nn.Module):
    """The deterministic policy of a run: `[B, obs_dim]` observations -> `[B, act_dim]`
    actions inside the env's bounds (a single `[obs_dim]` observation works too)."""

    low: Tensor  # [act_dim] buffers: the env's action bounds
    high: Tensor

    def __init__(
        self,
        obs_dim: int,
        hidden: int,
        act_dim: int,
        low: list[float],
        high: list[float],
        env_id: str = "",
    ) -> None:
        super().__init__()
        self.env_id = env_id  # kept in the TorchScript file: `torch.jit.load(f).env_id`
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden),
            nn.LayerNorm(hidden, eps=LN_EPS),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.LayerNorm(hidden, eps=LN_EPS),
            nn.ReLU(),
            nn.Linear(hidden, act_dim),
            nn.Tanh(),
        )
        self.register_buffer("low", torch.tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(high, dtype=torch.float32))

    def forward(self, obs: Tensor) -> Tensor:
        action = self.net(obs)  # [B, act_dim] in [-1, 1]
        return self.low + (action + 1.0) * 0.5 * (self.high - self.low)


def env_actor(policy: Policy) -> EnvActor:
    """The stored policy as an `EnvActor`, its weights copied from the stored row."""
    layout = policy.layout
    net, params = actor_from_policy(policy)  # checks the format and the row's size
    actor = EnvActor(
        layout["obs_dim"],
        layout["hidden"],
        layout["act_dim"],
        layout["low"],
        layout["high"],
        str(layout.get("env_id", "")),
    )
    linears = [m for m in actor.net if isinstance(m, nn.Linear)]
    norms = [m for m in actor.net if isinstance(m, nn.LayerNorm)]
    parts = net.split(params)  # each slot as [1, *shape]
    view = dict(zip(net.slots, parts, strict=True))
    with torch.no_grad():
        for i, layer in enumerate(net.layers):
            linears[i].weight.copy_(view[layer.weight][0].T)  # stored [in, out]
            linears[i].bias.copy_(view[layer.bias][0, 0])
            if layer.norm_gain is not None and layer.norm_bias is not None:
                norms[i].weight.copy_(view[layer.norm_gain][0, 0])
                norms[i].bias.copy_(view[layer.norm_bias][0, 0])
    # A policy to run, not to train: its actions come out as plain tensors (`.numpy()` works).
    return actor.requires_grad_(False).eval()


def check_policy_path(out: Path) -> None:
    """Refuse a path the export cannot write before anything is read."""
    from mddpg_cli.outputs import check_output_file

    check_output_file(out, "--out", SUFFIXES)
    if out.suffix.lower() == ".onnx":
        try:
            import onnx  # noqa: F401
            import onnxscript  # noqa: F401  # torch's ONNX exporter needs both
        except ImportError:
            raise MddpgError(
                f"--out {out}: writing ONNX needs the onnx packages; {ONNX_PACKAGES}, "
                "or write a TorchScript .pt file."
            ) from None


def write_policy(policy: Policy, out: Path) -> None:
    """Write the stored policy to `out`: TorchScript for `.pt`, ONNX for `.onnx`."""
    check_policy_path(out)
    actor = env_actor(policy)
    if out.suffix.lower() == ".pt":
        with warnings.catch_warnings():
            # torch marks TorchScript deprecated, yet it is what plain PyTorch loads with
            # no code of ours (`torch.jit.load`); the files stay loadable.
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.jit.save(torch.jit.script(actor), str(out))
        return
    example = torch.zeros(1, int(policy.layout["obs_dim"]))
    with _quiet_exporter():
        program: Any = torch.onnx.export(
            actor,
            (example,),
            dynamo=True,
            input_names=["obs"],
            output_names=["action"],
            dynamic_shapes={"obs": {0: torch.export.Dim("batch")}},
            verbose=False,
        )
    import onnx

    model = program.model_proto
    onnx.helper.set_model_props(model, {"env_id": actor.env_id})
    onnx.save(model, str(out))


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The ONNX exporter logs notes (e.g. on torchvision) that are no concern of the user."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)
