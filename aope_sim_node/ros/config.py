"""The simulator node's parameters, and the order-set parameters every node of a deployment shares.

Apart from the node (no ROS import), so that the launcher declares its options from these fields (and reads the
node's log, ANNOUNCED_POLICY) without loading rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass

from aope_interfaces_py.param_fields import ConfigError, config_field
from aope_sim_node.sim.contract import SEED_LIMIT, episode_seeds
from aope_sim_node.sim.orders import OrderSet, load_orders

__all__ = ["ANNOUNCED_POLICY", "OrderParameters", "SimConfig"]

ANNOUNCED_POLICY = "announced policy"
"""The simulator's log says '<AGENT> announced policy …' for each announcement it accepts (launch reads it)."""


@dataclass(frozen=True)
class OrderParameters:
    """The order set a node works on: parameters shared by the nodes of a deployment (their configs embed these)."""

    orders: str = config_field("LM", "order set: LM | HM | PATH.csv | generated:low-mix:SEED | generated:high-mix:SEED")
    locations: str = config_field("", "storage-location file, for orders:=PATH.csv")
    t_ofs: float = config_field(0.0, "t_ofs in ksec of the terminal reward (0 = the order set's own)", minimum=0.0)

    def load_orders(self) -> OrderSet:
        return load_orders(self.orders, locations=self.locations or None, t_ofs=self.t_ofs or None)


@dataclass(frozen=True)
class SimConfig(OrderParameters):
    """The simulator node's parameters (one ROS parameter per field)."""

    backend: str = config_field("", "simulator backend cpp | python ('' = $AOPE_SIM_BACKEND, else cpp)")
    seed: int = config_field(1, "seed of the first episode; the start episodes use seed, seed+1, ...",
                             minimum=0, maximum=SEED_LIMIT - 1)
    episodes: int = config_field(1, "episodes to run at start", minimum=0)
    serve: bool = config_field(False, "after the start episodes, stay up and run the seeds sent on run_episodes")
    run_id: int = config_field(0, "run id of the deployment, carried in every episode message (the episode uid is "
                                  "run, episode, seed); only agents of this run are answered", minimum=0,
                               maximum=2**53)
    real_time_factor: float = config_field(0.0, "sim seconds per wall second; 0 = as fast as the agents answer",
                                           minimum=0.0, dynamic=True)
    announce_timeout_s: float = config_field(30.0, "wall seconds to wait for the four agents' announcements",
                                             minimum=0.1)
    answer_timeout_s: float = config_field(1.0, "wall seconds before a pending request is sent again", minimum=0.01)
    agent_lost_timeout_s: float = config_field(60.0, "wall seconds without a valid answer before giving up (with "
                                               "fallback: from the agent's first missed deadline, without any answer "
                                               "since, until it counts as lost and the fallback answers its requests "
                                               "at once)", minimum=0.1)
    fallback: str = config_field("", "fallback policy per agent, FR,PC,PR1,PR2 (built-in policies the compiled core "
                                     "plays, e.g. F3,P7,R4,S2): answers a decision whose answer misses the deadline, "
                                     "of a lost agent, or whose answer was rejected ('' = none: wait for every answer; "
                                     "aope_sim_node.episode.fallback)")
    decision_deadline_ms: float = config_field(200.0, "with fallback: wall milliseconds from a request to its "
                                                      "answer before the fallback policy answers it", minimum=1.0)
    wait_for_recorder: bool = config_field(False, "also wait for the recorder's ready announcement before starting")
    recorder_timeout_s: float = config_field(10.0, "wall seconds to wait, once the agents are there, for the ready "
                                             "announcement of a recorder running already (announced on this machine "
                                             "or found on recorder/ready; then start without it, with a warning)",
                                             minimum=0.0)
    trace_dir: str = config_field("", "write each episode's decision trace (vectors format) into this directory")
    results_path: str = config_field("", "append one JSON line per episode (results and round-trip latencies)")
    progress_path: str = config_field("", "while an episode runs, rewrite this JSON file every second with its "
                                          "episode, seed and sim time so far (launch.sh shows slow episodes' progress)")
    ended_agents_path: str = config_field("", "with fallback: the file where launch.sh lists the agents whose node "
                                              "ended for good (read when a deadline passes): the fallback answers "
                                              "their decisions at once, as a lost agent's")
    policy_label: str = config_field("", "policy name for trace headers ('' = from the agents' policy ids)")
    viz_hz: float = config_field(0.0, "wall-clock rate (Hz) of the scene (markers) and unit statuses, published as "
                                      "sim time reaches them (0 = none; needs real_time_factor > 0)", minimum=0.0)
    foxglove: int = config_field(0, "port of a Foxglove WebSocket server on 127.0.0.1 that serves the scene and "
                                    "statuses live (0 = none; needs viz_hz > 0)", minimum=0, maximum=65535)

    def __post_init__(self) -> None:
        if self.backend not in ("", "cpp", "python"):
            raise ConfigError(f"parameter 'backend' must be '', 'cpp' or 'python', got {self.backend!r}")
        try:
            episode_seeds(self.seed, self.episodes, "parameter 'seed'", "parameter 'episodes'")
        except ValueError as error:
            raise ConfigError(str(error)) from None
        if self.episodes == 0 and not self.serve:
            raise ConfigError("parameter 'episodes' is 0 and 'serve' is false: there is nothing to run")
        if self.viz_hz > 0 and self.real_time_factor == 0:
            raise ConfigError("parameter 'viz_hz' needs 'real_time_factor' > 0: the scene is published in paced "
                              "runs only, so that lockstep runs stay untouched")
        if self.foxglove and self.viz_hz == 0:
            raise ConfigError("parameter 'foxglove' needs 'viz_hz' > 0: the live server serves what is published")
        if self.agent_lost_timeout_s < self.answer_timeout_s:
            raise ConfigError(f"parameter 'agent_lost_timeout_s' ({self.agent_lost_timeout_s}) must be at least "
                              f"'answer_timeout_s' ({self.answer_timeout_s})")
