"""Write one episode as a decision trace in the format of ../shared/vectors/README.md.

    python -m aope_trainer.trace --orders LM --seed 1 --policy first-valid --out t.jsonl.gz

The file format (reader and writer) lives in aope_agents.traces; `replay:FILE` plays a trace back.
"""

from __future__ import annotations

import argparse
import sys

from aope_agents.episode import run_episode
from aope_agents.errors import PolicyError
from aope_agents.registry import resolve
from aope_agents.traces import TraceWriter
from aope_sim_node.api import DecisionRequest, SimError
from aope_sim_node.core import Simulator
from aope_sim_node.orders import OrderDataError
from aope_trainer.headless import add_orders_arguments, orders_from_args

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trace", description=__doc__.split("\n\n")[0])
    add_orders_arguments(parser)
    parser.add_argument("--seed", type=int, default=1, help="episode seed (default 1)")
    parser.add_argument("--policy", required=True, help="policy spec (see aope_agents.registry)")
    parser.add_argument("--out", required=True, help="output trace, .jsonl.gz")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        orders = orders_from_args(args)
        policy = resolve(args.policy)
        sim = Simulator(orders)
        with TraceWriter(args.out, dataset=orders.name, seed=args.seed, policy=policy.name) as writer:

            def record(request: DecisionRequest, action: int, log_prob: float) -> None:
                writer.decision(request.agent, request.frame, action, request.mask, sim.actor_input(),
                                sim.global_state())

            end = run_episode(sim, policy, args.seed, on_decision=record)
            writer.end(end.t_end, end.makespan_s, end.decisions)
    except (OrderDataError, PolicyError, SimError, ValueError, OSError) as error:
        print(f"trace: {error}", file=sys.stderr)
        return 2
    print(f"{args.out}: {orders.name} seed {args.seed} {policy.name}: {end.n_decisions} decisions,"
          f" t_end {end.t_end} ({end.makespan_s:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
