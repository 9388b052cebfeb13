"""The batched population: one update of N agents equals N independent DDPG agents."""

from __future__ import annotations

import resource

import pytest
import torch

from mddpg_cli.buffer import Batch
from mddpg_cli.memory import keep_freed_memory
from mddpg_cli.population import AGENT_TENSORS, PRECISIONS, Hyper, Population
from tests.reference import ReferenceDDPG, flat_from_mlp, mlp_from_stack

OBS, ACT, B = 4, 2, 16
HYPER = Hyper(gamma=0.99, tau=0.05, actor_lr=1e-3, critic_lr=2e-3)


def _population(
    agents: int, seed: int = 0, hidden: int = 16, precision: str = "fp32"
) -> Population:
    return Population(
        OBS,
        ACT,
        agents,
        hidden=hidden,
        critic_layer_norm=False,
        final_init=3e-3,
        hyper=HYPER,
        generator=torch.Generator().manual_seed(seed),
        device=torch.device("cpu"),
        precision=PRECISIONS[precision],
    )


def _batch(agents: int, seed: int, terminated_rate: float = 0.3, size: int = B) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(agents, size, OBS, generator=g),
        act=torch.rand(agents, size, ACT, generator=g) * 2 - 1,
        rew=torch.randn(agents, size, 1, generator=g),
        next_obs=torch.randn(agents, size, OBS, generator=g),
        terminated=(torch.rand(agents, size, 1, generator=g) < terminated_rate).float(),
    )


def _row(batch: Batch, e: int) -> Batch:
    return Batch(*(t[e : e + 1] for t in batch))


def _copy_agents(source: Population) -> list[Population]:
    """One single-agent population per agent of `source`, each a copy of that agent."""
    hidden = source.actor_net.sizes[1]
    alone = [_population(1, hidden=hidden) for _ in range(source.agents)]
    for e, single in enumerate(alone):
        single.set_agent(0, source.agent(e))
    return alone


def _assert_same_agent(a: Population, e: int, b: Population, f: int) -> None:
    mine, theirs = a.agent(e), b.agent(f)
    for name in AGENT_TENSORS:
        torch.testing.assert_close(mine[name], theirs[name], rtol=1e-5, atol=1e-6, msg=name)


def test_one_agent_update_equals_textbook_ddpg_with_torch_adam() -> None:
    pop = _population(1)
    ref = ReferenceDDPG(
        mlp_from_stack(pop.actor_net, pop.actor),
        mlp_from_stack(pop.critic_net, pop.critic),
        gamma=HYPER.gamma,
        tau=HYPER.tau,
        actor_lr=HYPER.actor_lr,
        critic_lr=HYPER.critic_lr,
    )
    for step in range(5):
        batch = _batch(1, step)
        pop.update(batch)
        ref.update(Batch(*(t[0] for t in batch)))
    for mine, theirs, stack in (
        (pop.actor, ref.actor, pop.actor_net),
        (pop.critic, ref.critic, pop.critic_net),
        (pop.actor_target, ref.actor_target, pop.actor_net),
        (pop.critic_target, ref.critic_target, pop.critic_net),
    ):
        torch.testing.assert_close(mine, flat_from_mlp(stack, theirs), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("width", [16, 64, 256], ids=["narrow", "wide", "benchmark"])
def test_three_batched_agents_equal_three_independent_agents(threads: int, width: int) -> None:
    """Wide layers on 2 threads run one GEMM per agent; all else runs batched GEMMs.
    "benchmark" is the throughput benchmark's 256-256 networks and batch 256."""
    together = _population(3, hidden=width)
    together.actor.add_(0.01 * torch.randn_like(together.actor))  # make the agents differ
    alone = _copy_agents(together)
    for step in range(4):
        batch = _batch(3, step, size=width)
        together.update(batch)
        for e, single in enumerate(alone):
            single.update(_row(batch, e))
    for e, single in enumerate(alone):
        _assert_same_agent(together, e, single, 0)


def test_agents_outside_the_update_keep_parameters_targets_and_optimizer_state() -> None:
    pop = _population(3)
    pop.update(_batch(3, 0))  # give every agent non-zero Adam moments
    before = [pop.agent(e) for e in range(3)]
    live = torch.tensor([0, 2])
    pop.update(_batch(2, 1), live, gathered=True)
    after = [pop.agent(e) for e in range(3)]
    for name in AGENT_TENSORS:
        assert torch.equal(after[1][name], before[1][name]), name
        assert not torch.equal(after[0][name], before[0][name]), name
        assert not torch.equal(after[2][name], before[2][name]), name
    assert pop.adam_step.flatten().tolist() == [2.0, 1.0, 2.0]


def test_subset_update_equals_updating_those_agents_alone() -> None:
    pop = _population(3)
    pop.actor.add_(0.01 * torch.randn_like(pop.actor))
    solo = _population(1)
    solo.set_agent(0, pop.agent(2))
    batch = _batch(1, 5)
    pop.update(batch, torch.tensor([2]), gathered=True)
    solo.update(batch)
    _assert_same_agent(pop, 2, solo, 0)


def test_broadcast_copies_every_tensor_of_the_selected_agent_to_all() -> None:
    pop = _population(3)
    for step in range(2):
        pop.update(_batch(3, step))
    pop.update(
        _batch(1, 9), torch.tensor([1]), gathered=True
    )  # agent 1 now differs from the others
    chosen = pop.agent(1)
    assert not torch.equal(chosen["critic"], pop.agent(0)["critic"])
    pop.broadcast(1)
    for e in range(3):
        for name, value in pop.agent(e).items():
            assert torch.equal(value, chosen[name]), name


def test_termination_stops_the_bootstrap_and_truncation_keeps_it() -> None:
    pop = _population(1)
    batch = _batch(1, 0)
    ended = batch._replace(terminated=torch.ones_like(batch.terminated))
    going_on = batch._replace(terminated=torch.zeros_like(batch.terminated))
    y_ended = pop.td_target(pop.actor_target, pop.critic_target, ended)
    y_going = pop.td_target(pop.actor_target, pop.critic_target, going_on)
    torch.testing.assert_close(y_ended, batch.rew)
    next_act = pop.actor_net(pop.actor_target, batch.next_obs)
    next_q = pop.critic_net(pop.critic_target, torch.cat([batch.next_obs, next_act], -1))
    torch.testing.assert_close(y_going, batch.rew + HYPER.gamma * next_q)


def test_actor_loss_leaves_the_critic_untouched_when_critic_lr_is_tiny() -> None:
    # The actor's loss must flow through the critic's action input only.
    pop = Population(
        OBS,
        ACT,
        1,
        hidden=16,
        critic_layer_norm=False,
        final_init=3e-3,
        hyper=Hyper(gamma=0.99, tau=0.0 + 1e-9, actor_lr=1e-3, critic_lr=1e-3),
        generator=torch.Generator().manual_seed(0),
        device=torch.device("cpu"),
    )
    batch = _batch(1, 0)
    y = pop.td_target(pop.actor_target, pop.critic_target, batch)
    critic = pop.critic.clone().requires_grad_(True)  # one agent: the buffer is its own
    q = pop.critic_net(critic, torch.cat([batch.obs, batch.act], -1))
    (q - y).pow(2).mean().backward()
    assert critic.grad is not None
    expected_m = 0.1 * critic.grad  # Adam's first moment after one step of the critic loss alone
    pop.update(batch)
    torch.testing.assert_close(pop.critic_m, expected_m, rtol=1e-5, atol=1e-8)


def test_agents_with_different_step_counts_update_like_independent_agents() -> None:
    together = _population(3)
    together.update(_batch(1, 0), torch.tensor([1]), gathered=True)  # agent 1: one step ahead
    alone = _copy_agents(together)
    batch = _batch(3, 1)
    together.update(batch)
    for e, single in enumerate(alone):
        single.update(_row(batch, e))
        _assert_same_agent(together, e, single, 0)
    assert together.adam_step.flatten().tolist() == [1.0, 2.0, 1.0]


@pytest.mark.parametrize("precision", ["bf16", "bf16-actor", "bf16-critic"])
def test_bf16_updates_follow_fp32_updates_and_keep_fp32_weights_and_adam_state(
    precision: str,
) -> None:
    full, low = _population(3, hidden=64), _population(3, hidden=64, precision=precision)
    before = {name: getattr(full, name).clone() for name in ("actor", "critic")}
    for step in range(5):
        batch = _batch(3, step, size=64)
        full_losses, low_losses = full.update(batch), low.update(batch)
        for f, lo in zip(full_losses, low_losses, strict=True):
            torch.testing.assert_close(lo, f, rtol=0.05, atol=1e-3)
    for name in AGENT_TENSORS:
        assert getattr(low, name).dtype == torch.float32, name
    for name, start in before.items():
        moved_full, moved_low = getattr(full, name) - start, getattr(low, name) - start
        assert float(torch.nn.functional.cosine_similarity(moved_full, moved_low, dim=0)) > 0.99


@pytest.mark.parametrize(("precision", "low"), [("bf16-actor", "actor"), ("bf16-critic", "critic")])
def test_bf16_in_one_network_leaves_the_other_network_computing_in_fp32(
    precision: str, low: str
) -> None:
    mixed = _population(2, hidden=64, precision=precision)
    mixed.update(_batch(2, 0, size=64))
    high = "critic" if low == "actor" else "actor"
    assert getattr(mixed, f"{low}_grad").dtype == torch.bfloat16  # its products' gradients
    assert getattr(mixed, f"{high}_grad").dtype == torch.float32


def test_updates_reuse_freed_memory_instead_of_faulting_in_fresh_pages() -> None:
    if not keep_freed_memory():
        pytest.skip("not glibc")
    pop, batch = _population(3, hidden=256), _batch(3, 0, size=256)  # MB-sized activations
    for _ in range(5):
        pop.update(batch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        pop.update(batch)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 20 * 100  # glibc's defaults: about 400 page faults per update
