"""Algorithm 1 end to end on real Gymnasium/MuJoCo envs, with a sink that keeps records."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mddpg_cli.run import Run
from tests.conftest import ListSink, solo


def _train(sink: ListSink, **settings: object) -> Run:
    pack = solo(**settings)
    pack.run([sink])
    pack.close()
    return pack.runs[0]


def test_budget_counts_the_steps_of_all_agents(sink: ListSink) -> None:
    run = _train(sink, algo="multi", env="Pendulum-v1", steps=1000)
    assert run.env_steps == 1000
    # Three agents step together, so one agent takes about a third of the steps.
    assert run.agent_steps == sum(max(r.lengths) for r in sink.episodes)
    assert sum(sum(r.lengths) for r in sink.episodes) == 1000
    assert sink.episodes[-1].env_steps == 1000


def test_budget_ending_inside_an_episode_ends_that_episode(sink: ListSink) -> None:
    _train(sink, algo="multi", env="Pendulum-v1", steps=700)  # 600 per full 3-agent episode
    last = sink.episodes[-1]
    assert sum(last.lengths) == 100
    assert last.lengths == [34, 33, 33]  # the lowest-index live agents take the last steps


def test_distributor_is_the_agent_with_the_highest_return(sink: ListSink) -> None:
    pack = solo(algo="multi", env="Pendulum-v1", steps=3000)  # 5 episodes of 600 steps
    selected: list[tuple[int, list[float], torch.Tensor]] = []

    class Watching(ListSink):
        def episode(self, record) -> None:  # type: ignore[no-untyped-def]
            super().episode(record)
            selected.append((record.selected_agent, record.returns, pack.population.actor))

    watcher = Watching()
    pack.run([watcher])
    for agent, returns, _ in selected:
        assert agent == int(np.argmax(returns))
        assert returns[agent] == max(returns)
    # After the selection every agent holds the distributor's weights.
    pop = pack.population
    for name, value in pop.agent(0).items():
        assert all(torch.equal(value, pop.agent(e)[name]) for e in range(1, 3)), name
    assert len(selected) == 5
    assert len({agent for agent, _, _ in selected}) > 1  # not always the first agent


def test_each_agent_explores_with_its_own_behaviour(sink: ListSink) -> None:
    _train(sink, algo="multi", env="Pendulum-v1", steps=600)
    returns = sink.episodes[0].returns
    assert len(set(returns)) == 3


def test_done_agents_stop_while_the_others_go_on(sink: ListSink) -> None:
    _train(sink, algo="multi", env="InvertedPendulum-v5", steps=600, learning_starts=32)
    lengths = [r.lengths for r in sink.episodes]
    assert any(len(set(ls)) > 1 for ls in lengths), lengths
    assert sum(sum(ls) for ls in lengths) == 600


def test_termination_is_stored_and_truncation_is_not() -> None:
    pack = solo(algo="ddpg", env="InvertedPendulum-v5", steps=300)
    pack.run([ListSink()])
    terminated = pack.buffers.contents(0)["terminated"][:, 0]
    episodes = pack.runs[0].episodes
    # Every finished InvertedPendulum episode of a weak policy ends by falling over.
    assert int(terminated.sum()) in (episodes - 1, episodes)
    pendulum = solo(algo="ddpg", env="Pendulum-v1", steps=400)
    pendulum.run([ListSink()])
    assert int(pendulum.buffers.terminated[:400].sum()) == 0  # only time-limit truncations


def test_same_seed_gives_identical_episode_returns() -> None:
    runs = []
    for _ in range(2):
        sink = ListSink()
        _train(sink, algo="multi", env="Pendulum-v1", steps=900, seed=3)
        runs.append([(r.returns, r.sigma, r.distance) for r in sink.episodes])
    assert runs[0] == runs[1]


def test_different_seeds_give_different_returns() -> None:
    a, b = ListSink(), ListSink()
    _train(a, algo="ddpg", env="Pendulum-v1", steps=200, seed=0)
    _train(b, algo="ddpg", env="Pendulum-v1", steps=200, seed=1)
    assert a.episodes[0].returns != b.episodes[0].returns


def test_ddpg_has_no_parameter_noise_and_ddpg_param_adapts_sigma() -> None:
    plain, param = ListSink(), ListSink()
    _train(plain, algo="ddpg", env="Pendulum-v1", steps=400)
    _train(param, algo="ddpg-param", env="Pendulum-v1", steps=600)
    assert all(r.sigma is None and r.distance is None for r in plain.episodes)
    sigmas = [r.sigma for r in param.episodes]
    assert sigmas[0] == 0.1
    assert all(r.distance is not None and r.distance > 0 for r in param.episodes)
    for before, after, record in zip(sigmas, sigmas[1:], param.episodes, strict=False):
        assert record.distance is not None
        expected = before * 1.01 if record.distance < 0.2 else before / 1.01
        assert abs(after - expected) < 1e-12  # type: ignore[operator]


def _count_adaptations(run: Run) -> list[float]:
    distances: list[float] = []
    adapted = run._adapted

    def spy(d: float) -> float:
        distances.append(d)
        return adapted(d)

    run._adapted = spy  # type: ignore[method-assign]
    return distances


def test_sigma_adapts_once_per_episode_by_default(sink: ListSink) -> None:
    pack = solo(algo="ddpg-param", env="Pendulum-v1", steps=600)
    distances = _count_adaptations(pack.runs[0])
    pack.run([sink])
    assert len(distances) == 3 == len(sink.episodes)


def test_adapt_every_adapts_sigma_inside_episodes(sink: ListSink) -> None:
    pack = solo(algo="ddpg-param", env="Pendulum-v1", steps=200, adapt_every=50)
    distances = _count_adaptations(pack.runs[0])
    pack.run([sink])
    assert len(distances) == 4  # at env steps 50, 100, 150 and 200, none at episode end
    assert pack.runs[0].counters.sigma != 0.1


@pytest.mark.parametrize("shared", [True, False])
def test_shared_perturbation_gives_every_agent_the_same_perturbed_actor(shared: bool) -> None:
    pack = solo(algo="multi", env="Pendulum-v1", steps=600, shared_perturbation=shared)
    run = pack.runs[0]
    run.start_episode()
    net = pack.population.actor_net
    acting = [net.select(pack.acting.current(), [e]) for e in run.members]
    pack.close()
    # One eps for all agents with the switch on, one eps_i per agent with it off.
    assert [torch.equal(acting[0], other) for other in acting[1:]] == [shared, shared]
    assert run.start_actor is not None and not torch.equal(acting[0], run.start_actor)


def test_evaluations_run_at_the_first_episode_end_after_each_mark_and_at_the_end(
    sink: ListSink,
) -> None:
    _train(sink, algo="ddpg", env="Pendulum-v1", steps=1000, eval_every=300)
    # Pendulum episodes end every 200 steps: the marks 300, 600 and 900 are evaluated at
    # 400, 600 and (with the final evaluation) 1000.
    assert [e.env_steps for e in sink.evaluations] == [400, 600, 1000]
    kinds = [p.kind for p in sink.policies]
    assert kinds[-1] == "final" and "best" in kinds


def test_evaluation_uses_the_env_s_own_time_limit_not_the_run_s(sink: ListSink) -> None:
    pack = solo(algo="ddpg", env="Pendulum-v1", steps=200, max_episode_steps=50)
    pack.run([sink])
    assert [sum(r.lengths) for r in sink.episodes] == [50, 50, 50, 50]  # training: 50
    env = pack.eval_envs[0]
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps, done = steps + 1, terminated or truncated
    pack.close()
    assert steps == 200  # Pendulum-v1's own limit


def test_evaluation_is_deterministic_for_a_fixed_policy() -> None:
    run = solo(algo="ddpg", env="Pendulum-v1", steps=200).runs[0]
    a, b = run.evaluate(), run.evaluate()
    assert a.returns == b.returns


def test_perturbed_training_keeps_the_noise_in_the_trained_agent(sink: ListSink) -> None:
    pack = solo(
        algo="multi",
        env="Pendulum-v1",
        steps=600,
        perturbed_training=True,
        learning_starts=10_000,
    )
    start = pack.population.agent(0)["actor"]
    pack.run([sink])
    # No updates ran, so the distributor differs from its start only by the kept noise.
    assert not torch.equal(pack.population.agent(0)["actor"], start)


def test_unperturbed_training_without_updates_leaves_the_distributor_unchanged(
    sink: ListSink,
) -> None:
    pack = solo(algo="multi", env="Pendulum-v1", steps=600, learning_starts=10_000)
    start = pack.population.agent(0)["actor"]
    pack.run([sink])
    assert torch.equal(pack.population.agent(0)["actor"], start)
