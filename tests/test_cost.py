"""The cost model: what a pack does (counted exactly), the rates measured on real packs,
the database's packs that scale them, and the words a plan is said in."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest

from mddpg_cli import cost
from mddpg_cli.config import build_config
from mddpg_cli.cost import Member, Work
from mddpg_cli.runner import execute
from mddpg_cli.store import Store
from mddpg_cli.trainer import Pack
from tests.conftest import ListSink, connected, tiny_config

DDPG = Member(
    agents=1, steps=100, learning_starts=10, eval_every=50, eval_episodes=2, eval_length=20
)
MULTI = Member(
    agents=3, steps=90, learning_starts=9, eval_every=50, eval_episodes=2, eval_length=20
)


def test_a_pack_steps_until_its_longest_budget_and_updates_once_each_run_holds_its_start() -> None:
    # ddpg: 100 loop steps, updating from the 10th (index 9); multi: 30 loop steps of 3
    # agents, updating from the 3rd (index 2, when its buffer holds 9).
    assert (DDPG.loops, DDPG.first_update, MULTI.loops, MULTI.first_update) == (100, 9, 30, 2)
    # Stages [0, 2): 4 agents step, none update; [2, 9): 4 step, 3 update;
    # [9, 30): 4 and 4; [30, 100): ddpg alone.
    assert cost.work([DDPG, MULTI]) == Work(
        agent_steps=2 * 4 + 7 * 4 + 21 * 4 + 70 * 1,  # = 190, both budgets
        updates=7 + 21 + 70,
        agent_updates=7 * 3 + 21 * 4 + 70 * 1,
        # ddpg evaluates at 50 and 100 (the budget is a mark), multi at 50 and 90
        eval_steps=(2 + 2) * 2 * 20,
    )


def test_the_work_so_far_grows_to_the_whole_pack() -> None:
    assert cost.work([DDPG, MULTI], loops=2) == Work(8, 0, 0, 0)
    # at loop 30 ddpg is at env step 30 (no mark yet), multi at its budget of 90
    assert cost.work([DDPG, MULTI], loops=30).eval_steps == (0 + 2) * 2 * 20
    assert cost.work([DDPG, MULTI], loops=10**6) == cost.work([DDPG, MULTI])


def test_a_resumed_run_is_priced_for_what_is_left() -> None:
    resumed = Member(agents=1, steps=100, done=60, learning_starts=10, eval_every=50)
    assert (resumed.loops, resumed.first_update) == (40, 0)  # its buffer is restored
    assert resumed.evaluations(40) == 1  # the mark at 100; the one at 50 is done
    assert Member(agents=1, steps=100, eval_every=0).evaluations(100) == 1  # only the end


def test_a_run_evaluates_at_most_once_per_episode_end() -> None:
    # 3 agents x 1,000-step episodes: an episode end every 3,000 env steps, so the marks
    # every 1,000 give one evaluation per episode end, and the budget one more.
    multi = Member(agents=3, steps=10_000, eval_every=1000, eval_length=1000)
    assert multi.evaluations(multi.loops) == 3 + 1
    # Pendulum's 200-step episodes, a mark every 300: evaluations at 400, 600 and at
    # the budget of 1,000 (which stands for the mark at 900).
    ddpg = Member(agents=1, steps=1000, eval_every=300, eval_length=200)
    assert ddpg.evaluations(ddpg.loops) == 3


def test_the_model_counts_what_a_real_pack_does() -> None:
    configs = [
        build_config(dict(algo="ddpg", steps=1000, hidden=16, batch_size=8, learning_starts=10,
                    eval_every=300, eval_episodes=1)),
        build_config(dict(algo="multi", steps=900, hidden=16, batch_size=8, learning_starts=9,
                    eval_every=300, eval_episodes=1)),
    ]  # fmt: skip
    pack = Pack(configs)
    sinks = [ListSink(), ListSink()]
    pack.begin(sinks)
    loops = 0
    while any(run.training for run in pack.runs):
        pack.step()
        loops += 1
    pack.close()
    members = [cost.member(c, 200) for c in configs]  # Pendulum: 200 steps
    assert loops == max(m.loops for m in members) == 1000
    assert cost.work(members).agent_steps == sum(run.env_steps for run in pack.runs) == 1900
    assert [m.evaluations(m.loops) for m in members] == [len(s.evaluations) for s in sinks]


def test_rates_measured_on_a_real_pack_cover_the_mixes_it_goes_through() -> None:
    configs = [
        build_config(dict(algo="ddpg", steps=600, hidden=16, batch_size=8)),
        build_config(dict(algo="multi", steps=600, hidden=16, batch_size=8)),
    ]
    measured = cost.measure(configs, seconds=0.2)
    rates = measured.rates
    assert all(math.isfinite(r) and r >= 0 for r in rates.vector())
    assert rates.step > 0 and rates.update + rates.agent_update > 0 and rates.eval_step > 0
    # All four agents until multi's 200 loop steps, then ddpg's one alone.
    assert (measured.fewest, measured.most) == (1, 4)
    assert measured.covers(3) and not measured.covers(8)
    assert rates.seconds(cost.work([cost.member(c, 200) for c in configs])) > 0


def test_rates_are_measured_once_per_machine_and_shape_and_kept(
    monkeypatch: pytest.MonkeyPatch, fresh_rates: Path
) -> None:
    configs = [build_config(dict(algo="ddpg", steps=600, hidden=16, batch_size=8))]
    first = cost.estimate([configs], workers=1, seconds=0.2)
    assert "rates measured over 0.2 s" in first.sources["Pendulum-v1"]
    kept = json.loads((fresh_rates / "rates.json").read_text())
    ((key, entries),) = kept.items()
    assert cost.machine() in key and len(entries) == 1

    def no_measuring(*_: Any) -> None:
        raise AssertionError("measured again")

    monkeypatch.setattr(cost, "measure", no_measuring)
    again = cost.estimate([configs], workers=1, seconds=0.2)
    assert again.seconds == first.seconds
    assert "rates measured earlier on this machine" in again.sources["Pendulum-v1"]
    # Another shape, or many more agents than were measured, is not covered: measured.
    wider = [build_config(dict(algo="ddpg", steps=600, hidden=24, batch_size=8))]
    with pytest.raises(AssertionError, match="measured again"):
        cost.estimate([wider], workers=1, seconds=0.2)
    with pytest.raises(AssertionError, match="measured again"):
        cost.estimate([configs * 8], workers=1, seconds=0.2)


@pytest.mark.parametrize("damaged", ["{not json", "[1, 2]", '{"key": 3}', "KEY"])
def test_a_damaged_rates_file_is_measured_over(fresh_rates: Path, damaged: str) -> None:
    configs = [build_config(dict(algo="ddpg", steps=600, hidden=16, batch_size=8))]
    key = cost._rates_key(configs)
    text = json.dumps({key: [{"rates": "x"}]}) if damaged == "KEY" else damaged
    (fresh_rates / "rates.json").write_text(text)
    found = cost.estimate([configs], workers=1, seconds=0.2)
    assert "rates measured over 0.2 s" in found.sources["Pendulum-v1"]
    kept = json.loads((fresh_rates / "rates.json").read_text())
    assert cost.kept_rates(configs) is not None and key in kept


def test_kept_rates_hold_for_the_methods_and_evaluation_episodes_they_were_measured_on(
    fresh_rates: Path,
) -> None:
    ddpg = [build_config(dict(algo="ddpg", steps=600, hidden=16, batch_size=8))]
    cost.keep_rates(ddpg, cost.Measured(cost.Rates(1e-3, 0.0, 0.0, 1e-5), 1, 1))
    assert cost.kept_rates(ddpg) is not None
    multi = [dataclasses.replace(ddpg[0], algo="multi", agents=1)]
    more_episodes = [dataclasses.replace(ddpg[0], eval_episodes=10)]
    assert cost.kept_rates(multi) is None and cost.kept_rates(more_episodes) is None


def test_packs_are_placed_on_the_workers_longest_first() -> None:
    assert cost.schedule([3, 5, 3, 4], workers=2) == 8  # 5 + 3 and 4 + 3
    assert cost.schedule([3, 5], workers=4) == 5
    assert cost.schedule([], workers=2) == 0


@pytest.mark.parametrize(
    ("seconds", "said"),
    [
        (20, "under a minute"),
        (12 * 60 + 10, "about 12 min"),
        (100 * 60, "about 1.7 hours"),
        (3.4 * 3600, "about 3.4 hours (several hours)"),
    ],
)
def test_a_time_is_said_in_minutes_or_plainly_in_hours(seconds: float, said: str) -> None:
    assert cost.duration(seconds) == said


def test_finished_packs_in_the_database_are_found_by_their_shapes(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, _, _ = grid_db
    store = Store(str(db), create=False)
    rows = [r for r in store.runs() if r.env_id == "Pendulum-v1"]
    config = build_config({**rows[0].config, "agents": 0})
    stored = cost.stored_packs(store, config)
    assert len(stored) == 2  # the grid's two Pendulum packs of three runs
    packs = {r.pack for r in rows}
    walls = sorted(max(r.wall_s for r in rows if r.pack == p) for p in packs)
    assert sorted(p.wall for p in stored) == walls
    assert sum(c.agents for p in stored for c in p.configs) == 2 + 2 + 2 * 3
    other = build_config({**rows[0].config, "agents": 0, "batch_size": 7})
    assert cost.stored_packs(store, other) == []  # other shapes: no match
    # a run trained alone is a pack of one
    alone = tmp_path / "alone.db"
    execute(tiny_config(steps=300), str(alone))
    (one,) = cost.stored_packs(Store(str(alone), create=False), tiny_config(steps=300))
    assert len(one.configs) == 1 and one.wall > 0


def test_stored_packs_scale_the_estimate_at_the_rates_of_their_own_mix_of_methods(
    tmp_path: Path,
) -> None:
    """A stored pack of ddpg and multi runs prices at ddpg-and-multi rates, even when the
    planned pack is multi alone (as after an edit of one method) and costs 5x more."""
    ddpg = build_config(dict(algo="ddpg", steps=600, hidden=16, batch_size=8))
    multi = dataclasses.replace(ddpg, algo="multi", agents=3)
    mixed_rates = cost.Rates(1e-3, 2e-3, 1e-4, 1e-5)
    cost.keep_rates([ddpg, multi], cost.Measured(mixed_rates, 1, 8))
    cost.keep_rates([multi, multi], cost.Measured(cost.Rates(5e-3, 1e-2, 5e-4, 5e-5), 1, 8))
    db = tmp_path / "runs.db"
    store = Store(str(db))
    for config in (ddpg, multi):  # one finished pack of both, 100 s on the clock
        run_id = store.create_run(config.to_dict(), device="cpu", pack="p1")
        store.finish_run(run_id, "finished")
    with connected(db) as con:
        con.execute("update runs set wall_s = 100.0")
    con.close()
    found = cost.estimate([[multi, multi]], workers=1, stores=[Store(str(db), create=False)])
    steps = cost.eval_length("Pendulum-v1")
    price = mixed_rates.seconds(cost.work([cost.member(c, steps) for c in (ddpg, multi)]))
    assert f"scaled by {100.0 / price:.2f} to 1 finished pack(s)" in found.sources["Pendulum-v1"]
