"""Packs: many runs of one env trained as one batched population, each still its own run."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from mddpg_cli.config import TrainConfig, build_config
from mddpg_cli.errors import MddpgError
from mddpg_cli.trainer import Pack
from tests.conftest import ListSink, resumed, solo, stopped_at, tiny_config

# All three methods, different seeds and budgets, on an env whose episodes end at
# different times (InvertedPendulum terminates when the pole falls).
MIXED = [
    dict(algo="ddpg", seed=0, steps=900),
    dict(algo="ddpg-param", seed=1, steps=1200),
    dict(algo="multi", seed=2, steps=1500),
    dict(algo="multi", seed=3, steps=1200, ou_sigma=0.3),
]
COMMON: dict[str, Any] = dict(env="InvertedPendulum-v5", eval_every=400, checkpoint_every=400)


def _configs(**extra: Any) -> list[Any]:
    return [tiny_config(**COMMON, **run, **extra) for run in MIXED]


def _history(sink: ListSink) -> list[Any]:
    return [(r.returns, r.lengths, r.sigma, r.distance, r.critic_loss) for r in sink.episodes] + [
        e.returns for e in sink.evaluations
    ]


def _train_pack(configs: list[Any]) -> tuple[Pack, list[ListSink]]:
    pack = Pack(configs)
    sinks = [ListSink() for _ in configs]
    pack.run(sinks)
    return pack, sinks


def test_the_same_pack_twice_gives_bit_identical_runs() -> None:
    _, first = _train_pack(_configs())
    _, second = _train_pack(_configs())
    for a, b in zip(first, second, strict=True):
        assert _history(a) == _history(b)


def test_each_run_of_a_pack_keeps_its_own_budget_and_ends_finished() -> None:
    pack, sinks = _train_pack(_configs())
    for run, sink, settings in zip(pack.runs, sinks, MIXED, strict=True):
        assert run.env_steps == settings["steps"]
        assert sum(sum(r.lengths) for r in sink.episodes) == settings["steps"]
        assert sink.ends == [("finished", None)]
        assert sink.policies[-1].kind == "final"
        assert len(sink.episodes[0].returns) == run.config.agents


def test_a_run_in_a_pack_starts_exactly_as_it_would_alone() -> None:
    """Same random numbers: before any update, a run's episodes in a pack are its solo
    run's; and after its first updates it matches its solo run to float tolerance."""
    no_updates = _configs(learning_starts=10**6)
    _, packed = _train_pack(no_updates)
    for config, sink in zip(no_updates, packed, strict=True):
        alone = ListSink()
        Pack([config]).run([alone])
        assert [r.returns for r in sink.episodes] == [r.returns for r in alone.episodes]

    few_updates = [
        tiny_config(**COMMON, **{**run, "learning_starts": run["steps"] - 60}) for run in MIXED
    ]
    pack = Pack(few_updates)
    pack.run([ListSink() for _ in few_updates])
    for run in pack.runs:
        single = Pack([run.config])
        single.run([ListSink()])
        for e, f in zip(run.members, single.runs[0].members, strict=True):
            mine, theirs = pack.population.agent(e), single.population.agent(f)
            for name in ("actor", "critic", "actor_m", "critic_v"):
                torch.testing.assert_close(mine[name], theirs[name], rtol=1e-3, atol=1e-5)


def test_a_stopped_pack_resumed_from_its_checkpoints_equals_one_never_stopped() -> None:
    _, reference = _train_pack(_configs())
    first = stopped_at(_configs(), 500)
    assert all(sink.ends[-1][0] == "interrupted" for sink in first)
    second = resumed(_configs(), [sink.checkpoints[-1] for sink in first])
    for a, b, ref in zip(first, second, reference, strict=True):
        done = len(a.checkpoints[-1]["counters"]["eval_history"])
        evaluations = a.evaluations[:done] + b.evaluations
        kept = a.checkpoints[-1]["counters"]["episodes"]
        assert [r.returns for r in a.episodes[:kept] + b.episodes] == [
            r.returns for r in ref.episodes
        ]
        assert [e.returns for e in evaluations] == [e.returns for e in ref.evaluations]


def test_a_run_resumed_in_another_pack_continues_as_in_its_own() -> None:
    """An agent's arithmetic does not depend on its place in the population."""
    configs = _configs()
    _, reference = _train_pack(configs)
    first = stopped_at(configs, 500)
    # The two multi runs go on in a pack of their own, in the other order.
    second = resumed([configs[3], configs[2]], [first[k].checkpoints[-1] for k in (3, 2)])
    for sink, k in zip(second, (3, 2), strict=True):
        kept = first[k].checkpoints[-1]["counters"]["episodes"]
        got = [r.returns for r in first[k].episodes[:kept] + sink.episodes]
        assert got == [r.returns for r in reference[k].episodes]


def test_runs_that_differ_in_an_update_setting_cannot_share_a_pack() -> None:
    with pytest.raises(MddpgError, match="actor_lr"):
        Pack([tiny_config(actor_lr=1e-3), tiny_config(actor_lr=1e-4)])
    with pytest.raises(MddpgError, match="env"):
        Pack([tiny_config(env="Pendulum-v1"), tiny_config(env="InvertedPendulum-v5")])


def test_a_pack_takes_configs_resolved_where_they_were_built() -> None:
    unresolved = TrainConfig(algo="multi", env="Pendulum-v1")  # agents 0: automatic
    assert not unresolved.is_resolved and build_config(unresolved.to_dict()).is_resolved
    assert build_config(unresolved.to_dict()).agents == 3
    with pytest.raises(ValueError, match="resolved configs"):
        Pack([unresolved])


def test_a_budget_that_ends_inside_an_episode_selects_among_agents_that_stepped() -> None:
    # Pendulum: 3 agents x 200 steps = 600 per episode; 700 leaves 100 steps for the last.
    pack = solo(algo="multi", env="Pendulum-v1", steps=700 - 66)
    sink = ListSink()
    pack.run([sink])
    last = sink.episodes[-1]
    assert last.lengths == [12, 11, 11] and not last.complete
    assert all(r.complete for r in sink.episodes[:-1])
    pack = solo(algo="multi", env="Pendulum-v1", steps=601)  # one agent steps once
    sink = ListSink()
    pack.run([sink])
    last = sink.episodes[-1]
    assert last.lengths == [1, 0, 0] and last.selected_agent == 0  # not an idle agent's 0.0
