"""The policy-swap study (the paper's Fig. 3): how much the makespan changes when one agent's policy is swapped from
the base framework's to another's — by default from CDSC to ILLR, one agent at a time.

    python -m aope_trainer.evaluation.swap_study --orders LM --base cdsc --swap illr --episodes 192 --seed 10001 \
        --json swap_LM.json --plot swap_LM.png [--over ros]

Runs N episodes (seeds S..S+N−1, the same for every configuration) with the base policy on all four agents, then
with `default=BASE,<agent>=SWAP` for each agent, then with the swap policy on all four. Each configuration's mean
makespan is compared with the base's: the change in percent, its 95 % confidence interval and Welch's t-test
(unequal variances, as the paper). `--over headless` (default) runs the episodes in worker processes; `--over ros`
runs them on one serving ROS deployment (launch.sh --serve) whose agent nodes take each configuration live through
their `policy` parameter — the swap while the system runs — and gives the same makespans, episode for episode.

BASE and SWAP are single policy specs for all agents (`cdsc`, `illr`, `ckpt:RUN@best`, a rule combination, …).
The JSON holds orders, orders_id, t_ofs, base, swap, over, seeds, per configuration (`rows`: agent — FR, PC, PR1,
PR2, or "none" for the base and "all" for the swap everywhere —, spec, policy, policies, mean_s, std_s (ddof 0, as
evaluate.sh; the t-test uses ddof 1), change_pct, change_pct_ci95, welch_t, welch_df, p_value, makespans_s), config,
command and code_revision.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.deploy.serving import DeploymentError, ServingDeployment
from aope_agents.policies.errors import PolicyError
from aope_agents.policies.registry import JointPolicy, resolve
from aope_agents.rollout.headless import ParallelConfig, seed_range
from aope_interfaces_py.provenance import check_results_file, provenance
from aope_interfaces_py.files import write_json_atomic
from aope_interfaces_py.agents import AGENT_NAMES
from aope_interfaces_py.cli import check_output_file, command_main, option
from aope_sim_node.sim.contract import SimError
from aope_sim_node.sim.orders import OrderDataError, OrderSet, OrdersConfig
from aope_trainer.evaluation.evaluate import evaluate

__all__ = ["OVER", "SwapStudyConfig", "main", "plot_study", "swap_specs", "welch_comparison"]

OVER = ("headless", "ros")
BASE_ROW, ALL_ROW = "none", "all"
"""the `agent` of the base configuration and of the swap on every agent"""


def swap_specs(base: str, swap: str) -> list[tuple[str, str]]:
    """(agent, spec) of every configuration: the base, each agent swapped alone, every agent swapped."""
    for flag, spec in (("--base", base), ("--swap", swap)):
        if "," in spec or "=" in spec.split(":", 1)[0]:  # a joint spec (fr=…, default=…), not one policy
            raise ValueError(f"{flag} must be one policy spec for every agent, got {spec!r}")
    return [(BASE_ROW, base), *((name, f"default={base},{name.lower()}={swap}") for name in AGENT_NAMES),
            (ALL_ROW, swap)]


def welch_comparison(base: np.ndarray, other: np.ndarray) -> dict[str, float | list[float] | None]:
    """`other`'s mean against `base`'s: the change in percent with its 95 % confidence interval (Welch's interval of
    the difference of the means, over the base mean) and Welch's t-test; None where undefined (no variance)."""
    from scipy import stats

    def finite(value: float) -> float | None:
        return float(value) if math.isfinite(value) else None

    change = 100.0 * (other.mean() / base.mean() - 1.0)
    if base.std() == 0.0 and other.std() == 0.0:
        return {"change_pct": float(change), "change_pct_ci95": None, "welch_t": None, "welch_df": None,
                "p_value": None}
    result = stats.ttest_ind(other, base, equal_var=False)
    interval = result.confidence_interval(0.95)
    ci = [finite(100.0 * bound / base.mean()) for bound in (interval.low, interval.high)]
    return {"change_pct": float(change), "change_pct_ci95": ci if None not in ci else None,
            "welch_t": finite(result.statistic), "welch_df": finite(result.df), "p_value": finite(result.pvalue)}


@dataclass(frozen=True, kw_only=True)
class SwapStudyConfig(ParallelConfig, OrdersConfig):
    base: str = option("cdsc", help="the policy of every agent before the swap (one spec)")
    swap: str = option("illr", help="the policy swapped in, one agent at a time, then on all (one spec)")
    seed: int = option(10001, help="first episode seed S")
    episodes: int = option(192, help="episodes per configuration N: seeds S..S+N-1")
    over: str = option("headless", help="headless: worker processes; ros: one serving ROS deployment whose agent"
                                        " nodes take each configuration live")
    ros_dir: str = option("runs/ros", help="--over ros: where the deployment writes its logs (<dir>/<run id>/logs)")
    json: str | None = option(None, help="write the results to this JSON file")
    plot: str | None = option(None, help="write the percentage changes as a PNG bar chart (like the paper's Fig. 3)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.over not in OVER:
            raise ValueError(f"--over must be one of {', '.join(OVER)}, got {self.over!r}")
        seed_range(self.seed, self.episodes)
        if self.episodes < 2:
            raise ValueError(f"--episodes must be >= 2 (a t-test needs a variance), got {self.episodes}")
        swap_specs(self.base, self.swap)
        check_results_file("--json", self.json)
        check_output_file("--plot", self.plot)

    @property
    def seeds(self) -> list[int]:
        return seed_range(self.seed, self.episodes)


Runner = Callable[[str, JointPolicy], list[float]]
"""(spec, its resolved policies) → the makespans of the study's seeds, in seed order"""


def _headless_runner(config: SwapStudyConfig, orders: OrderSet) -> Runner:
    def run(spec: str, policy: JointPolicy) -> list[float]:
        return [end.makespan_s for end in evaluate(orders, spec, config.seeds, config.jobs,
                                                   progress=not config.no_progress)]
    return run


def _study(config: SwapStudyConfig, orders: OrderSet, run: Runner) -> list[dict[str, Any]]:
    rows = []
    base_makespans: np.ndarray | None = None
    print(_TABLE_HEADER, flush=True)
    for agent, spec in swap_specs(config.base, config.swap):
        policy = resolve(spec, orders)
        makespans = np.array(run(spec, policy))
        row: dict[str, Any] = {"agent": agent, "spec": spec, "policy": policy.name, "policies": policy.provenance,
                               "mean_s": float(makespans.mean()), "std_s": float(makespans.std())}
        if base_makespans is None:
            base_makespans = makespans
        else:
            row |= welch_comparison(base_makespans, makespans)
        rows.append(row | {"makespans_s": makespans.tolist()})
        print(_format_row(row), flush=True)
    return rows


_TABLE_HEADER = (f"{'swapped':<7} {'mean_s':>9}   {'std_s':>6}    {'change':>9} {'95 % interval':>18} {'t':>7}"
                 f" {'p':>8}  spec")
"""The study's table: a row per configuration, its spec last and whole (the columns before it have fixed widths)."""


def _format_row(row: dict[str, Any]) -> str:
    change = interval = t = p = ""
    if "change_pct" in row:
        ci = row["change_pct_ci95"]
        change = f"{row['change_pct']:+.2f} %"
        interval = f"[{ci[0]:+.2f}, {ci[1]:+.2f}]" if ci is not None else ""
        if row["p_value"] is not None:
            t, p = f"{row['welch_t']:.2f}", f"{row['p_value']:.2g}"
    return (f"{row['agent']:<7} {row['mean_s']:>9.1f} ± {row['std_s']:>6.1f} s  {change:>9} {interval:>18} {t:>7}"
            f" {p:>8}  {row['spec']}")


def plot_study(rows: Sequence[dict[str, Any]], title: str, out: str | Path) -> None:
    """A bar per swapped configuration: its percentage change of the mean makespan, the 95 % interval as error bar
    and the p-value above."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display here
    from matplotlib import pyplot as plt

    swapped = [row for row in rows if "change_pct" in row]
    labels = [row["agent"] if row["agent"] != ALL_ROW else "all four" for row in swapped]
    changes = np.array([row["change_pct"] for row in swapped])
    errors = np.array([[row["change_pct"] - row["change_pct_ci95"][0], row["change_pct_ci95"][1] - row["change_pct"]]
                       if row["change_pct_ci95"] else [0.0, 0.0] for row in swapped]).T
    figure, axis = plt.subplots(figsize=(7, 4.5))
    bars = axis.bar(labels, changes, yerr=errors, capsize=4,
                    color=["tab:blue"] * (len(swapped) - 1) + ["tab:gray"])
    for bar, row, low, high in zip(bars, swapped, *errors, strict=True):
        if row["p_value"] is not None:  # beyond the end of the error bar
            above = bar.get_height() >= 0
            axis.annotate(f"p={row['p_value']:.1e}", (bar.get_x() + bar.get_width() / 2,
                                                       bar.get_height() + (high if above else -low)),
                          textcoords="offset points", xytext=(0, 4 if above else -12), ha="center", fontsize=8)
    axis.axhline(0.0, color="black", linewidth=0.8)
    axis.set_ylabel("change of the mean makespan (%)")
    axis.set_xlabel("agent whose policy is swapped")
    axis.set_title(title)
    figure.tight_layout()
    figure.savefig(out, dpi=120)
    plt.close(figure)


def _run(config: SwapStudyConfig, argv: list[str]) -> int:
    orders = config.load_orders()
    for _, spec in swap_specs(config.base, config.swap):
        resolve(spec, orders)  # every configuration's policies exist and fit before anything runs
    seeds = config.seeds
    print(f"orders {orders.name} (sha256 {orders.sha256[:12]}), seeds {seeds[0]}..{seeds[-1]}, over {config.over}")
    print(f"base {config.base}\nswap {config.swap}")
    if config.over == "ros":
        request_ids = itertools.count(1)
        with ServingDeployment(Path(config.ros_dir), config.orders, config.locations, config.t_ofs) as deployment:
            def run(spec: str, policy: JointPolicy) -> list[float]:
                deployment.use_policy(spec, policy)  # live: the agent nodes take it between two requests
                return [end.makespan_s for end in deployment.run(next(request_ids), seeds).ends]
            rows = _study(config, orders, run)
    else:
        rows = _study(config, orders, _headless_runner(config, orders))
    title = f"{orders.name}: {config.base} → {config.swap}, {len(seeds)} episodes each"
    if config.plot:
        plot_study(rows, title, config.plot)
    if config.json:
        write_json_atomic(config.json, {
            "orders": orders.name, "orders_id": orders.id(), "t_ofs": orders.t_ofs, "base": config.base,
            "swap": config.swap, "over": config.over, "seeds": {"first": seeds[0], "count": len(seeds)},
            "rows": rows, "config": asdict(config), **provenance("aope_trainer.evaluation.swap_study", argv)})
    return 0


main = command_main(SwapStudyConfig, "swap_study", __doc__, _run,
                    errors=(OrderDataError, PolicyError, SimError, ValueError, DeploymentError))


if __name__ == "__main__":
    raise SystemExit(main())
