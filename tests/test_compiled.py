"""The compiled update (`compile on`) keeps the eager update's promises: it computes the
same DDPG step to float tolerance, an agent's bits do not depend on its place or its
population's size, the same pack twice gives the same bits, and a stopped pack resumed
from its checkpoints is bit for bit the pack never stopped."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from mddpg_cli import trainer
from mddpg_cli.buffer import Batch
from mddpg_cli.config import COMPILE_FROM, stored_config
from mddpg_cli.networks import CPU_BF16_KERNELS
from mddpg_cli.population import PRECISIONS, Hyper, Population
from mddpg_cli.trainer import Pack
from tests.conftest import ListSink, resumed, stopped_at, tiny_config

OBS, ACT, BATCH = 4, 1, 32


def _population(
    agents: int, compiled: bool, precision: str = "fp32", block: int = 16
) -> Population:
    return Population(
        OBS, ACT, agents, hidden=16, critic_layer_norm=False, final_init=3e-3,
        hyper=Hyper(0.99, 0.005, 1e-3, 1e-3), generator=torch.Generator().manual_seed(0),
        device=torch.device("cpu"), compiled=compiled, precision=PRECISIONS[precision],
        block=block,
    )  # fmt: skip


def _batch(agents: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(agents, BATCH, OBS, generator=g),
        torch.rand(agents, BATCH, ACT, generator=g) * 2 - 1,
        torch.randn(agents, BATCH, 1, generator=g),
        torch.randn(agents, BATCH, OBS, generator=g),
        (torch.rand(agents, BATCH, 1, generator=g) < 0.1).float(),
    )


def test_the_compiled_update_computes_the_eager_update() -> None:
    eager, compiled = _population(3, False), _population(3, True)
    for k in range(20):
        losses = eager.update(_batch(3, k)), compiled.update(_batch(3, k))
        torch.testing.assert_close(losses[0], losses[1], rtol=1e-4, atol=1e-6)
    for name in ("actor", "critic", "actor_target", "critic_m", "critic_v"):
        torch.testing.assert_close(getattr(eager, name), getattr(compiled, name))


def test_the_compiled_bf16_update_computes_the_eager_bf16_update() -> None:
    eager, compiled = _population(3, False, "bf16"), _population(3, True, "bf16")
    for k in range(5):
        losses = eager.update(_batch(3, k)), compiled.update(_batch(3, k))
        torch.testing.assert_close(losses[0], losses[1], rtol=0.02, atol=1e-3)
    # Where bf16 products are computed in fp32, the compiled update rounds their operands
    # as the eager one does: had inductor dropped that round trip through bf16, the
    # weights would be 2e-3 apart after these steps (as far as bf16 is from fp32).
    close = {"rtol": 0.01, "atol": 1e-3} if CPU_BF16_KERNELS else {"rtol": 1e-3, "atol": 1e-4}
    for name in ("actor", "critic"):
        torch.testing.assert_close(getattr(eager, name), getattr(compiled, name), **close)


@pytest.mark.parametrize("precision", ["fp32", "bf16", "bf16-actor", "bf16-critic"])
def test_a_compiled_agent_has_the_same_bits_in_any_population_of_two_or_more(
    precision: str,
) -> None:
    big, small = _population(5, True, precision), _population(2, True, precision)
    for k in range(10):
        batch = _batch(5, k)
        big.update(batch)
        small.update(Batch(*(t[3:5] for t in batch)))  # agents 3 and 4 of the big one
    for e, f in ((3, 0), (4, 1)):
        mine, theirs = big.agent(e), small.agent(f)
        assert all(torch.equal(mine[n], theirs[n]) for n in mine), (e, f)


def test_gathered_agents_and_their_passengers_in_a_compiled_update() -> None:
    """Agents 0 and 2 gathered with agent 3 as a passenger (computed, not stepped) step
    as in an update of every agent; agents 1 and 3 keep every tensor."""
    full, gathered = _population(4, True), _population(4, True)
    batch = _batch(4, 0)
    full.update(batch, torch.tensor([0, 2]))
    before = [gathered.agent(e) for e in (1, 3)]
    losses = gathered.update(
        Batch(*(t[[0, 2, 3]] for t in batch)), torch.tensor([0, 2, 3]), gathered=True,
        passengers=1,
    )  # fmt: skip
    assert losses[0].shape == (2,)
    for e in (0, 2):
        mine, theirs = gathered.agent(e), full.agent(e)
        assert all(torch.equal(mine[n], theirs[n]) for n in mine), e
    for e, kept in zip((1, 3), before, strict=True):
        now = gathered.agent(e)
        assert all(torch.equal(now[n], kept[n]) for n in now), e


def _same_agents(a: Population, b: Population, agents: range) -> bool:
    return all(torch.equal(a.agent(e)[n], b.agent(e)[n]) for e in agents for n in a.agent(e))


def test_a_compiled_update_in_blocks_gives_every_agent_the_bits_of_one_call() -> None:
    """10 agents in blocks of 4 (the last block, agents 6-9, computes 6 and 7 again) step
    bit for bit as in one call of all 10, every agent live or some."""
    whole, blocks = _population(10, True, block=16), _population(10, True, block=4)
    assert (whole.block, blocks.block) == (10, 4)
    for k in range(3):
        batch = _batch(10, k)
        live = None if k < 2 else torch.tensor([1, 5, 8])
        losses = whole.update(batch, live), blocks.update(batch, live)
        assert all(torch.equal(x, y) for x, y in zip(*losses, strict=True))
    assert _same_agents(whole, blocks, range(10))


def test_gathered_blocks_with_passengers_step_only_the_live_agents() -> None:
    """5 live agents of 10 gathered in blocks of 4 (the second block holds one live agent
    and three passengers) step as in an update of every agent; the rest keep their bits."""
    full, gathered = _population(10, True), _population(10, True, block=4)
    before = _population(10, True, block=4)
    batch, live = _batch(10, 0), [0, 2, 3, 7, 9]
    full.update(batch, torch.tensor(live))
    order = [*live, 1, 4, 5]  # three passengers fill the second block
    losses = gathered.update(
        Batch(*(t[order] for t in batch)), torch.tensor(order), gathered=True, passengers=3
    )
    assert losses[0].shape == (5,)
    assert _same_agents(gathered, full, range(10))
    assert _same_agents(gathered, before, range(10)) is False
    assert _same_agents(gathered, before, range(1, 2))  # a passenger keeps its bits
    with pytest.raises(ValueError, match="blocks of 4"):
        gathered.update(Batch(*(t[:3] for t in batch)), torch.tensor([0, 1, 2]), gathered=True)


def test_a_run_stored_before_the_setting_continues_eager() -> None:
    stored = tiny_config(steps=COMPILE_FROM).to_dict()
    del stored["compile"]
    assert stored_config(stored).compile == "off"
    assert stored_config({**stored, "compile": "on"}).compile == "on"


def test_auto_compiles_long_cpu_runs_only() -> None:
    assert tiny_config(steps=COMPILE_FROM).compile == "on"
    assert tiny_config(steps=COMPILE_FROM - 1).compile == "off"
    assert tiny_config(steps=COMPILE_FROM, precision="bf16").compile == "on"
    assert tiny_config(steps=COMPILE_FROM, threads=2).compile == "on"
    assert tiny_config(steps=10, compile="on").compile == "on"


MIXED = [
    dict(algo="ddpg", seed=0, steps=700),
    dict(algo="multi", seed=2, steps=900),
    dict(algo="ddpg-param", seed=1, steps=800),
]
COMMON: dict[str, Any] = dict(
    env="InvertedPendulum-v5", eval_every=300, checkpoint_every=300, compile="on"
)


def _configs() -> list[Any]:
    return [tiny_config(**COMMON, **run) for run in MIXED]


def _train(configs: list[Any]) -> list[ListSink]:
    sinks = [ListSink() for _ in configs]
    Pack(configs).run(sinks)
    return sinks


@pytest.mark.slow
def test_a_compiled_pack_twice_and_stopped_and_resumed_gives_the_same_bits() -> None:
    reference = _train(_configs())
    again = _train(_configs())
    assert [[r.returns for r in s.episodes] for s in again] == [
        [r.returns for r in s.episodes] for s in reference
    ]
    first = stopped_at(_configs(), 400)
    second = resumed(_configs(), [sink.checkpoints[-1] for sink in first])
    for a, b, ref in zip(first, second, reference, strict=True):
        kept = a.checkpoints[-1]["counters"]["episodes"]
        got = [r.returns for r in a.episodes[:kept] + b.episodes]
        assert got == [r.returns for r in ref.episodes]


@pytest.mark.slow
def test_a_compiled_pack_gathers_a_size_once_met_often_and_the_bits_do_not_change(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A size of live agents is computed with every agent until the pack has met it
    GATHER_AFTER times; after that it is gathered (compiled once). The runs train alike
    whichever way a step goes."""
    gathered: list[int] = []
    update = Population.update

    def spy(self: Population, batch: Batch, live: Any = None, **kw: Any) -> Any:
        if kw.get("gathered"):
            gathered.append(batch.obs.shape[0])
        return update(self, batch, live, **kw)

    monkeypatch.setattr(Population, "update", spy)
    trained = {}
    for after in (10**9, 0, 100):
        monkeypatch.setattr(trainer, "GATHER_AFTER", after)
        gathered.clear()
        pack, sinks = Pack(_configs()), [ListSink() for _ in MIXED]
        pack.run(sinks)
        # 5 agents: 1-2 live go as 2, 3-4 as 4, each once met more than `after` times
        assert pack.sizes_met.keys() == {2, 4}
        assert {n: gathered.count(n) for n in (2, 4)} == {
            n: max(0, met - after) for n, met in pack.sizes_met.items()
        }
        trained[after] = [[r.returns for r in s.episodes] for s in sinks]
    assert trained[0] == trained[10**9] == trained[100]
