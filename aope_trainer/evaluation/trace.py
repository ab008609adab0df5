"""Write one episode as a decision trace in the format of ../shared/vectors/README.md.

    python -m aope_trainer.evaluation.trace --orders LM --seed 1 --policy first-valid --out t.jsonl.gz

The file format (reader and writer) lives in aope_sim_node.sim.traces; `replay:FILE` plays a trace back.
"""

from __future__ import annotations

from dataclasses import dataclass

from aope_agents.rollout.episode import run_episode
from aope_agents.policies.errors import PolicyError
from aope_agents.policies.registry import resolve
from aope_sim_node.sim.traces import TraceWriter
from aope_sim_node.sim.contract import DecisionRequest, SimError, episode_seeds
from aope_sim_node.sim.simulator import Simulator
from aope_sim_node.sim.orders import OrderDataError, OrdersConfig
from aope_interfaces_py.cli import check_output_file, command_main, option

__all__ = ["TraceConfig", "main"]


@dataclass(frozen=True, kw_only=True)
class TraceConfig(OrdersConfig):
    seed: int = option(1, help="episode seed")
    policy: str = option(help="policy spec (aope_agents.policies.registry)")
    out: str = option(help="output trace, .jsonl.gz")

    def __post_init__(self) -> None:
        episode_seeds(self.seed, 1)
        check_output_file("--out", self.out)


def _run(config: TraceConfig, argv: list[str]) -> int:
    orders = config.load_orders()
    policy = resolve(config.policy, orders)
    sim = Simulator(orders)
    with TraceWriter(config.out, dataset=orders.name, seed=config.seed, policy=policy.name) as writer:

        def record(request: DecisionRequest, action: int, log_prob: float) -> None:
            writer.decision(request.agent, request.frame, action, request.mask, sim.actor_input(),
                            sim.global_state())

        end = run_episode(sim, policy, config.seed, on_decision=record)
        writer.end(end.t_end, end.makespan_s, end.decisions)
    print(f"{config.out}: {orders.name} seed {config.seed} {policy.name}: {end.n_decisions} decisions,"
          f" t_end {end.t_end} ({end.makespan_s:.1f} s)")
    return 0


main = command_main(TraceConfig, "trace", __doc__, _run,
                    errors=(OrderDataError, PolicyError, SimError, ValueError, OSError))


if __name__ == "__main__":
    raise SystemExit(main())
