"""Sweep the §17 rule combinations: screen all of them on a few seeds, re-evaluate the best on fresh seeds.

    python -m aope_trainer.evaluation.rule_sweep --orders LM --json aope_trainer/results/rule_sweep_LM.json

Protocol (AOPE_SPEC.md §17): all 8⁴ = 4096 combinations F<i>-P<j>-R<k>-S<l> on the screening seeds 1..8; the 40
with the lowest screening mean makespan re-evaluated on seeds 10001..10192; the best is the lowest mean there.
PR1 rules use the head-item reading (distance = 82 − x_head). The results file is written atomically as the sweep
goes and a run with the same file resumes where the last one stopped (it refuses a file made with other options).
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from aope_agents.policies.errors import PolicyError
from aope_agents.policies.rules import RULE_LETTERS, RULES_PER_AGENT, parse_rule
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.contract import EpisodeEnd, SimError
from aope_sim_node.sim.orders import OrderDataError, OrderSet, OrdersConfig
from aope_interfaces_py.cli import command_main, option
from aope_trainer.evaluation.evaluate import format_table, makespan_summary
from aope_agents.rollout.headless import ParallelConfig, Task, run_in_pool, seed_range
from aope_interfaces_py.provenance import code_revision, command_line, check_results_file
from aope_interfaces_py.files import write_json_atomic

__all__ = ["SweepConfig", "SweepError", "combinations", "main", "parse_rule_sets", "sweep"]

RESULT_KIND = "rule_sweep"
RESULT_FORMAT = 1
PR1_READING = "head-item: count = head-type run length R(c), distance = 82 - x_head(c)"
_SAVE_INTERVAL_S = 2.0


class SweepError(ValueError):
    """A results file that cannot be resumed with the given options (names the file and the field)."""


def combinations(rule_sets: Sequence[Sequence[int]]) -> list[str]:
    """Names 'F<i>-P<j>-R<k>-S<l>' of the product of the per-agent rule indices, FR varying slowest."""
    return ["-".join(f"{RULE_LETTERS[agent]}{index}" for agent, index in zip(AgentId, combo, strict=True))
            for combo in itertools.product(*rule_sets)]


def parse_rule_sets(text: str | None) -> list[list[int]]:
    """'F3,F1,P7,R4,R5,S2' → the rule indices per agent (agents not named keep all 8); None → all rules."""
    rule_sets: list[list[int]] = [[] for _ in AgentId]
    for name in (text.split(",") if text else []):
        rule = parse_rule(name.strip())
        if rule is None:
            raise ValueError(f"--rules: {name.strip()!r} is not a rule name (F0..F7, P0..P7, R0..R7, S0..S7)")
        if rule[1] not in rule_sets[rule[0]]:
            rule_sets[rule[0]].append(rule[1])
    return [sorted(indices) or list(range(RULES_PER_AGENT)) for indices in rule_sets]


@dataclass(frozen=True, kw_only=True)
class SweepConfig(ParallelConfig, OrdersConfig):
    json: str | None = option(None, help="results file: written as the sweep goes, resumed if present")
    screen_seed: int = option(1, help="first screening seed")
    screen_episodes: int = option(8, help="screening episodes per combination")
    final_seed: int = option(10001, help="first re-evaluation seed")
    final_episodes: int = option(192, help="re-evaluation episodes per combination")
    top: int = option(40, help="combinations re-evaluated")
    rules: str | None = option(None, help="restrict the rules, e.g. F1,F3,P7,R4,S2 (agents not named keep all 8)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.top < 1:
            raise ValueError(f"--top must be >= 1, got {self.top}")
        seed_range(self.screen_seed, self.screen_episodes, "screen-")
        seed_range(self.final_seed, self.final_episodes, "final-")
        parse_rule_sets(self.rules)
        check_results_file("--json", self.json)

    @property
    def screen_seeds(self) -> list[int]:
        return seed_range(self.screen_seed, self.screen_episodes, "screen-")

    @property
    def final_seeds(self) -> list[int]:
        return seed_range(self.final_seed, self.final_episodes, "final-")

    @property
    def rule_sets(self) -> list[list[int]]:
        return parse_rule_sets(self.rules)


def _settings(orders: OrderSet, config: SweepConfig) -> dict[str, Any]:
    """The fields a resumed run must share with the file it resumes."""
    screen_seeds, final_seeds, rule_sets = config.screen_seeds, config.final_seeds, config.rule_sets
    return {
        "kind": RESULT_KIND,
        "format": RESULT_FORMAT,
        "orders": orders.name,
        "orders_id": orders.id(),
        "t_ofs": orders.t_ofs,
        "pr1_reading": PR1_READING,
        "screen_seeds": {"first": screen_seeds[0], "count": len(screen_seeds)},
        "final_seeds": {"first": final_seeds[0], "count": len(final_seeds)},
        "top_n": config.top,
        "rules": {name: [f"{RULE_LETTERS[agent]}{i}" for i in rule_sets[agent]]
                  for agent, name in zip(AgentId, AGENT_NAMES, strict=True)},
    }


def _load_previous(path: Path, settings: dict[str, Any]) -> dict[str, Any]:
    if not path.exists():
        return {"screening": {}, "final": {}}
    try:
        previous = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise SweepError(f"{path}: cannot resume from it: {error}") from None
    for field, value in settings.items():
        if previous.get(field) != value:
            raise SweepError(f"{path}: cannot resume: field {field!r} is {previous.get(field)!r} in the file but"
                             f" {value!r} for this run (use another --json, or the same options)")
    return {"screening": dict(previous.get("screening", {})), "final": dict(previous.get("final", {}))}


class _Sweep:
    """The results so far, saved atomically at most every _SAVE_INTERVAL_S and at every stage's end."""

    def __init__(self, path: Path | None, header: dict[str, Any], previous: dict[str, Any]) -> None:
        self.path = path
        self.header = header
        self.screening: dict[str, float] = previous["screening"]
        self.final: dict[str, dict[str, float]] = previous["final"]
        self.summary: dict[str, Any] = {}
        self._saved_at = time.monotonic()

    def save(self, force: bool = False) -> None:
        if self.path is None or (not force and time.monotonic() - self._saved_at < _SAVE_INTERVAL_S):
            return
        # sorted by name, so that the file does not depend on the order in which workers finished
        write_json_atomic(self.path, {**self.header, **self.summary, "screening": dict(sorted(self.screening.items())),
                                      "final": dict(sorted(self.final.items()))})
        self._saved_at = time.monotonic()


def _run_stage(orders: OrderSet, names: list[str], seeds: list[int], jobs: int, progress: bool, description: str,
               on_done: Callable[[str, list[EpisodeEnd]], None]) -> None:
    tasks = [Task(name, tuple(seeds)) for name in names]
    for index, ends in run_in_pool(orders, tasks, jobs, description, progress):
        on_done(names[index], ends)


def sweep(orders: OrderSet, config: SweepConfig, command: str) -> dict[str, Any]:
    """Run (or resume) the sweep; returns what the results file holds at the end."""
    settings = _settings(orders, config)
    results_path = Path(config.json) if config.json else None
    previous = _load_previous(results_path, settings) if results_path is not None else {"screening": {}, "final": {}}
    state = _Sweep(results_path, {**settings, "config": asdict(config), "command": command,
                                  "code_revision": code_revision()}, previous)
    names = combinations(config.rule_sets)
    jobs, progress = config.jobs, not config.no_progress
    order = {name: index for index, name in enumerate(names)}

    def screened(name: str, ends: list[EpisodeEnd]) -> None:
        state.screening[name] = makespan_summary(ends)["mean_s"]
        state.save()

    _run_stage(orders, [n for n in names if n not in state.screening], config.screen_seeds, jobs, progress,
               f"screen {len(names)} combinations", screened)
    state.save(force=True)

    top = sorted(names, key=lambda name: (state.screening[name], order[name]))[: config.top]

    def evaluated(name: str, ends: list[EpisodeEnd]) -> None:
        state.final[name] = {**makespan_summary(ends), "screen_mean_s": state.screening[name]}
        state.save()

    _run_stage(orders, [n for n in top if n not in state.final], config.final_seeds, jobs, progress,
               f"re-evaluate top {len(top)}", evaluated)
    ranked = sorted(top, key=lambda name: (state.final[name]["mean_s"], order[name]))
    best = ranked[0]
    state.summary = {
        "best": {"name": best, "rules": dict(zip(AGENT_NAMES, best.split("-"), strict=True)), **state.final[best]},
        "best_mean_s": state.final[best]["mean_s"],
        "best_std_s": state.final[best]["std_s"],
        "top": [{"name": name, **state.final[name]} for name in ranked],
    }
    state.save(force=True)
    return {**state.header, **state.summary}


def _run(config: SweepConfig, argv: list[str]) -> int:
    orders = config.load_orders()
    result = sweep(orders, config, command_line("aope_trainer.evaluation.rule_sweep", argv))
    final = result["final_seeds"]
    print(f"orders {orders.name}: best of {len(result['top'])} re-evaluated on seeds {final['first']}.."
          f"{final['first'] + final['count'] - 1} (screening mean in the last column)")
    rows = [(entry["name"], final["count"], entry) for entry in result["top"][:10]]
    table = format_table(rows).split("\n")
    print("\n".join(f"{line}  {'screen_s' if i == 0 else format(rows[i - 1][2]['screen_mean_s'], '9.1f')}"
                    for i, line in enumerate(table)))
    print(f"best {result['best']['name']}: {result['best_mean_s']:.1f} ± {result['best_std_s']:.1f} s")
    return 0


main = command_main(SweepConfig, "rule_sweep", __doc__, _run,
                    errors=(OrderDataError, PolicyError, SimError, ValueError))


if __name__ == "__main__":
    raise SystemExit(main())
