"""Headless collection: episodes run with VecSimulator and written as the same wire messages the ROS deployment
publishes (requests, actions, applied decisions, episode start and end, policy info), to a bag directory with one
.mcap file per worker and a metadata.yaml listing them all.

    with Collector(CollectorConfig(orders="LM", workers=2)) as collector:
        result = collector.collect(resolve("random:0", load_orders("LM")), seeds=range(1, 65), out="runs/it0001")

Policies (or learned weights inside a policy object) are handed over in memory with each collect() call; the
worker processes, each holding its simulators, live as long as the Collector. Episode seeds follow
`--seed S --episodes N` → S … S+N−1, and each episode's uid is (config.run, its index in `seeds`, seed).

Stamps follow aope_sim_node.recording.stamps.stamps_ns: the physical sim tick of each message (its decision's tick, 0 for
the episode start and the policy info, t_end for the episode end, the clock's own value). No clock is read. The
/clock messages are those the simulator node publishes (stamps.clock_ticks), so that a headless bag holds
the messages of a ROS one.
"""

from __future__ import annotations

import contextlib
import functools
import json
import multiprocessing
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.policies.announcement import OrderFacts, policy_info
from aope_agents.policies.policy import PolicyBatch
from aope_agents.policies.registry import JointPolicy, resolve
from aope_agents.rollout.episode import run_vec_episodes
from aope_sim_node.sim.orders import OrderSet, OrdersConfig
from aope_interfaces_py import codec
from aope_interfaces_py.agents import AGENT_NAMES, OBS_DIMS, AgentId
from aope_interfaces_py.allocator import keep_freed_blocks
from aope_interfaces_py.topic_kinds import topic_kind
from aope_interfaces_py.topics import CLOCK_TYPE, FLOAT64_MULTI_ARRAY_TYPE, Topics
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.chunking import CHUNK_BYTES, EPISODE_END, EPISODE_START, EpisodeChunks
from aope_sim_node.recording.errors import BagError
from aope_sim_node.recording.rosbag2_metadata import BagFileInfo, OfferedQos, TopicSpec, write_bag_metadata
from aope_sim_node.recording.replay_data import write_replay_data
from aope_sim_node.episode.ledger import EpisodeLedger, simulator_version, start_facts
from aope_sim_node.sim.contract import EpisodeEnd, episode_line, episode_seeds
from aope_sim_node.sim.simulator import VecSimulator
from aope_trainer.data.ray_workers import RayPool
from aope_sim_node.recording.stamps import decision_ticks, encode_clocks, episode_clock_ticks, stamps_ns
from aope_sim_node.recording.wire_blocks import encode_block, encoder_for, layout_for
from aope_interfaces_py.cli import check_output_directory, option, parse_config, stop_signals_held

__all__ = [
    "CollectResult",
    "CollectCommand",
    "Collector",
    "CollectorConfig",
    "EpisodeBagWriter",
    "EpisodeBatch",
    "bag_topics",
    "main",
    "simulate_batch",
]



def bag_topics(topics: Topics) -> list[TopicSpec]:
    """Every AOPE topic and /clock with its type and offered QoS, from aope_interfaces_py: not the topics of other
    types, which only a running deployment has (its nodes' health, the scene of a paced run)."""
    from aope_interfaces_py.qos import PROFILES  # rclpy.qos: only its enums, no ROS process

    return [TopicSpec(spec.name, spec.type_name, OfferedQos.from_profile(PROFILES[spec.qos])) for spec in topics.all()
            if spec.type_name in (FLOAT64_MULTI_ARRAY_TYPE, CLOCK_TYPE)]


@dataclass(frozen=True, kw_only=True)
class CollectorConfig(OrdersConfig):
    """How headless collection runs and writes (collect.sh's options too)."""

    instance: str = option("", help="instance namespace of the topic names, as in the ROS deployment")
    run: int = option(0, help="run id of the episode uids")
    workers: int = option(1, help="worker processes, one .mcap file each (1 = collect in this process)")
    lockstep: int = option(16, help="episodes each worker steps together in one VecSimulator")
    zstd_level: int = option(1, help="zstd level of the chunks")
    chunk_bytes: int = option(CHUNK_BYTES, help="uncompressed bytes per chunk")
    backend: str | None = option(None, help="simulator backend cpp | python (default: $AOPE_SIM_BACKEND, else cpp)")
    ray: str | None = option(None, help="the workers as Ray actors: local (a private 127.0.0.1 instance) or ADDRESS")

    def __post_init__(self) -> None:
        for name, low in (("workers", 1), ("lockstep", 1), ("run", 0)):
            if getattr(self, name) < low:
                raise ValueError(f"--{name} must be >= {low}, got {getattr(self, name)}")


@dataclass
class _Steps:
    """One agent's decisions of a batch, appended step by step."""

    columns: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(self, **values: np.ndarray) -> None:
        for name, value in values.items():
            self.columns.setdefault(name, []).append(value)

    def stacked(self) -> dict[str, np.ndarray]:
        return {name: np.concatenate(parts) for name, parts in self.columns.items()}


class EpisodeBagWriter:
    """Writes AOPE wire messages of whole episode batches into one BagFileWriter, as blocks; the decisions' bytes
    are built by wire_blocks.BlockEncoder on the writer's compression threads, so the batch must stay unchanged
    until the writer finishes."""

    def __init__(self, writer: BagFileWriter, orders: OrderSet, topics: Topics, run: int, backend: str) -> None:
        self.writer = writer
        self.orders = orders
        self.topics = topics
        self.run = run
        self.backend = backend
        specs = bag_topics(topics)
        self.channels = {spec.name: writer.add_topic(spec) for spec in specs}
        self.kinds = {spec.name: topic_kind(spec.name, spec.type) for spec in specs}
        self._facts = OrderFacts(orders)
        self._start_facts = start_facts(orders, backend)

    def write_message(self, topic: str, tick: int, message: Any) -> None:
        self.write_messages(topic, [tick], [message])

    def write_messages(self, topic: str, ticks: Sequence[int], messages: Sequence[Any]) -> None:
        """Codec messages on one topic, stamped with their ticks; those of one layout go as one block."""
        groups: dict[tuple[Any, ...], tuple[Any, list[int]]] = {}
        for i, message in enumerate(messages):
            layout = layout_for(message)
            groups.setdefault(layout.dims, (layout, []))[1].append(i)
        for layout, members in groups.values():
            values = np.stack([codec.values_of(messages[i]) for i in members])
            columns = {name: values[:, stride : stride + size] for name, size, stride in layout.dims
                       if size > 0 and name != "wire_version"}
            stamps = stamps_ns(np.asarray([ticks[i] for i in members]))
            self.writer.write_block(self.channels[topic], stamps, stamps, encode_block(layout, columns, len(members)))

    def write_policy_infos(self, policy: JointPolicy, k_from: int = 0) -> None:
        for agent in AgentId:
            self.write_message(self.topics.policy_info(agent), 0,
                               policy_info(self.run, agent, policy[agent], self._facts, k_from=k_from))

    def episode_start(self, episode: int, seed: int, policy: JointPolicy) -> codec.EpisodeStartMsg:
        """The episode_start message the simulator node publishes for this episode."""
        return EpisodeLedger(self.topics, self.run, episode, seed).start_message(
            self._start_facts, {name: policy[agent].policy_id for name, agent in zip(AGENT_NAMES, AgentId)})

    def episode_end(self, episode: int, seed: int, t_end: int, decisions: dict[str, int],
                    n_clocks: int) -> codec.EpisodeEndMsg:
        """The episode_end message the simulator node publishes for this episode, every request answered once."""
        end = EpisodeEnd(seed, t_end, decisions)
        return EpisodeLedger.lockstep(self.topics, self.run, episode, end, n_clocks).end_message(end)

    def write_batch(self, batch: EpisodeBatch) -> None:
        """Every message of the batch's episodes, laid out by chunking.EpisodeChunks as one group (they were
        simulated together, and a cut of the file loses them together, never an episode of another batch): the
        answers and the /clock messages in a chunk of their own, which a training reader skips without
        decompressing it (read_episodes(skip_answers=True)); then the starts, the requests and applied decisions
        agent by agent, and the ends, after which the chunk ends. One group, not one per episode: each chunk's
        messages of one channel are one block to read, and episode by episode made 10× more blocks (the training
        read of a 64-episode batch took 1.6× as long)."""
        summaries = batch.summaries
        group = (self.run, summaries[0]["episode"], summaries[0]["seed"])
        chunks = EpisodeChunks(self.writer)
        for agent, columns in batch.decisions.items():
            for topic, write in self._decision_writes(agent, batch.policy[agent].policy_id, columns).items():
                chunks.add(group, write, kind=self.kinds[topic])
        clocks, n_clocks = self._clock_ticks(batch)
        stamps = stamps_ns(clocks)
        clock = self.topics.clock
        chunks.add(group, functools.partial(self.writer.write_block, self.channels[clock], stamps, stamps,
                                            encode_clocks(clocks)), kind=self.kinds[clock])
        chunks.add(group, functools.partial(
            self.write_messages, self.topics.episode_start, [0] * len(summaries),
            [self.episode_start(s["episode"], s["seed"], batch.policy) for s in summaries]), part=EPISODE_START)
        chunks.add(group, functools.partial(
            self.write_messages, self.topics.episode_end, [s["t_end"] for s in summaries],
            [self.episode_end(s["episode"], s["seed"], s["t_end"], s["decisions"], n)
             for s, n in zip(summaries, n_clocks)]), part=EPISODE_END)
        chunks.write()

    @staticmethod
    def _clock_ticks(batch: EpisodeBatch) -> tuple[np.ndarray, list[int]]:
        """The /clock values the simulator node would publish in the batch's episodes (episode after episode, in
        the order of batch.summaries), and their number in each episode."""
        episodes = np.concatenate([columns["episode"] for columns in batch.decisions.values()])
        ks = np.concatenate([columns["k"] for columns in batch.decisions.values()])
        ticks = np.concatenate([decision_ticks(np.full(len(columns["k"]), agent), columns["k"], columns["frame"])
                                for agent, columns in batch.decisions.items()])
        order = np.lexsort((ks, episodes))
        episodes, ticks = episodes[order], ticks[order]
        wanted = np.array([summary["episode"] for summary in batch.summaries])
        begins, ends = np.searchsorted(episodes, wanted, "left"), np.searchsorted(episodes, wanted, "right")
        # each episode's decision ticks in k order, then its t_end
        parts = [part for summary, begin, end in zip(batch.summaries, begins, ends)
                 for part in (ticks[begin:end], [summary["t_end"]])]
        starts = np.concatenate([[0], np.cumsum(ends - begins + 1)[:-1]])
        clocks, counts = episode_clock_ticks(np.concatenate(parts), starts)
        return clocks, counts.tolist()

    def _decision_writes(self, agent: AgentId, policy_id: str, steps: dict[str, np.ndarray]
                         ) -> dict[str, Callable[[], None]]:
        """The writes of one agent's requests, actions and applied decisions, by topic, each written when called:
        columns episode, seed, k, conveyor, frame, observation, mask, [rule_features], action, log_prob, global_state
        (rows in any order; the encoders take the kinds' wire fields from them by name). They are written episode by
        episode, in k order: consecutive messages then differ little, which makes the chunks compress faster and
        smaller (the message indexes carry the log times, so readers do not depend on this order)."""
        n = len(steps["k"])
        if n == 0:
            return {}
        order = np.lexsort((steps["k"], steps["episode"]))
        stamps = stamps_ns(decision_ticks(np.full(n, agent), steps["k"], steps["frame"]))[order]
        # float64 once: the three topics share these columns (BlockEncoder would convert them for each)
        columns: dict[str, Any] = {name: np.ascontiguousarray(column, dtype=np.float64)
                                   for name, column in steps.items()}
        columns.update(run=self.run, agent=int(agent), attempt=0, applied_frame=columns["frame"])  # lockstep

        def write(topic: str, message_kind: type[codec.WireMessage], **texts: str) -> Callable[[], None]:
            encoder = encoder_for(message_kind, columns, **texts)

            def fill(begin: int, end: int, out: np.ndarray) -> None:
                encoder.fill(order[begin:end], out)

            return functools.partial(self.writer.write_records, self.channels[topic], stamps, stamps,
                                     encoder.layout.message_bytes, fill, n=n)

        kinds = {self.topics.request(agent): (codec.DecisionRequestMsg, {}),
                 self.topics.action(agent): (codec.ActionMsg, {"policy": policy_id}),
                 self.topics.applied: (codec.DecisionAppliedMsg,
                                       {"policy": policy_id, "fallback": codec.FALLBACK_NONE})}
        return {topic: write(topic, message_kind, **texts) for topic, (message_kind, texts) in kinds.items()}


@dataclass(frozen=True)
class EpisodeBatch:
    """Episodes simulated together, held in memory until written."""

    policy: JointPolicy
    summaries: list[dict[str, Any]]
    """per episode: episode, seed, t_end, makespan_s, decisions"""
    decisions: dict[AgentId, dict[str, np.ndarray]]
    """per agent, the decision columns EpisodeBagWriter._decision_writes takes"""

    @property
    def n_decisions(self) -> int:
        return sum(len(columns["k"]) for columns in self.decisions.values())


class _DecisionRecorder:
    """The lockstep hook of simulate_batch: keeps every decision's wire-message content, per agent."""

    needs_actor_inputs = True
    """the observation is in every request"""

    def __init__(self, first_episode: int) -> None:
        self.first_episode = first_episode
        self.steps = {agent: _Steps() for agent in AgentId}
        self._vec: VecSimulator | None = None
        self._global_states = np.zeros((0, 0))

    def begin_step(self, vec: VecSimulator) -> None:
        self._vec = vec
        self._global_states = vec.global_states()

    def answered(self, agent: AgentId, rows: np.ndarray, batch: PolicyBatch, actor_inputs: np.ndarray | None,
                 actions: np.ndarray, log_probs: np.ndarray) -> None:
        vec = self._vec
        assert vec is not None and actor_inputs is not None  # begin_step came first; needs_actor_inputs
        record = {
            "episode": rows + self.first_episode, "seed": batch.seeds, "k": batch.ks,
            "conveyor": vec.conveyor[rows], "frame": vec.frame[rows],
            "observation": actor_inputs[rows, : OBS_DIMS[agent]], "mask": batch.masks,
            "action": np.asarray(actions, dtype=np.int64), "log_prob": np.asarray(log_probs, dtype=np.float64),
            "global_state": self._global_states[rows],
        }
        if batch.rule_features is not None:
            record["rule_features"] = batch.rule_features
        self.steps[agent].add(**record)


def simulate_batch(vec: VecSimulator, policy: JointPolicy, seeds: Sequence[int], first_episode: int) -> EpisodeBatch:
    """Run vec.n episodes (one per seed) in lockstep (run_vec_episodes), keeping every decision's wire-message
    content."""
    recorder = _DecisionRecorder(first_episode)
    ends = run_vec_episodes(vec, policy, seeds, recorder)
    summaries = [{"episode": first_episode + i, "seed": end.seed, "t_end": end.t_end, "makespan_s": end.makespan_s,
                  "decisions": end.decisions} for i, end in enumerate(ends)]
    steps = recorder.steps
    return EpisodeBatch(policy, summaries, {agent: steps[agent].stacked() for agent in AgentId if steps[agent].columns})


TaskResult = tuple[BagFileInfo, list[dict[str, Any]], tuple[float, float]]
"""what a worker returns for a task: the file written, the episode summaries, (simulate_s, write_s)"""


@dataclass(frozen=True)
class _Task:
    path: Path
    policy: JointPolicy
    seeds: tuple[int, ...]
    first_episode: int


class _Worker:
    """The simulators of one process, reused for every task it gets."""

    def __init__(self, config: CollectorConfig, orders: OrderSet) -> None:
        self.config = config
        self.orders = orders
        self._vecs: dict[int, VecSimulator] = {}

    def vec(self, n: int) -> VecSimulator:
        """A VecSimulator of exactly n episodes (the last batch of a task may be smaller), made once."""
        if n not in self._vecs:
            self._vecs[n] = VecSimulator(self.orders, n, backend=self.config.backend)
        return self._vecs[n]

    def run(self, task: _Task) -> TaskResult:
        """Simulate and write the task's episodes; also returns the seconds spent (simulating, writing)."""
        config = self.config
        summaries: list[dict[str, Any]] = []
        simulate_s = write_s = 0.0
        with BagFileWriter(task.path, zstd_level=config.zstd_level, chunk_bytes=config.chunk_bytes) as writer:
            out = EpisodeBagWriter(writer, self.orders, Topics(config.instance), config.run,
                                   self.vec(min(config.lockstep, len(task.seeds))).backend)
            write_replay_data(writer, self.orders, {
                "sim_version": simulator_version(),
                "run": str(config.run),
                "seeds": ",".join(str(seed) for seed in task.seeds),
                "policies": ",".join(f"{name}={task.policy[agent].policy_id}"
                                     for name, agent in zip(AGENT_NAMES, AgentId)),
                "policy_provenance": json.dumps(task.policy.provenance),
                "collector": repr(asdict(config)),
            })
            out.write_policy_infos(task.policy)
            for begin in range(0, len(task.seeds), config.lockstep):
                chunk = task.seeds[begin : begin + config.lockstep]
                started = time.perf_counter()
                batch = simulate_batch(self.vec(len(chunk)), task.policy, chunk, task.first_episode + begin)
                simulated = time.perf_counter()
                out.write_batch(batch)
                simulate_s += simulated - started
                write_s += time.perf_counter() - simulated
                summaries += batch.summaries
        return writer.info(), summaries, (simulate_s, write_s)


_WORKER: _Worker | None = None


def _init_worker(config: CollectorConfig, orders: OrderSet) -> None:
    global _WORKER
    # the parent stops the workers: a terminal's Ctrl-C, sent to the whole process group, is none of theirs (it
    # came blocked with the process, see _workers_starting, and is dropped here)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    keep_freed_blocks()  # each task reallocates the last one's batches and chunk buffers (allocator.py)
    _WORKER = _Worker(config, orders)


@contextlib.contextmanager
def _workers_starting() -> Iterator[None]:
    """While this thread may start worker processes: SIGINT blocked in it, and so in the processes, which inherit
    the mask (a Ctrl-C during their start-up waits in them until _init_worker ignores it, as
    multiprocessing.resource_tracker starts its process); and this process's own stop held until they are started
    (a KeyboardInterrupt half-way through sending a worker its start-up data made it die with a traceback)."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        with stop_signals_held():
            yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _run_task(task: _Task) -> TaskResult:
    if _WORKER is None:
        raise RuntimeError("collector worker used before its initializer ran")
    return _WORKER.run(task)


@dataclass(frozen=True)
class CollectResult:
    directory: Path
    files: list[BagFileInfo]
    episodes: list[dict[str, Any]]
    """one summary per seed, in the order of the seeds: episode, seed, t_end, makespan_s, decisions"""
    simulate_s: float = 0.0
    """seconds the workers spent simulating (summed over workers; the rest of their time went to writing)"""
    write_s: float = 0.0
    """seconds the workers spent encoding and writing the bag (summed over workers)"""


class Collector:
    """Reusable headless collection (see the module docstring). Close it, or use it as a context manager."""

    def __init__(self, config: CollectorConfig) -> None:
        self.config = config
        self.orders = config.load_orders()
        """read here once and handed to every worker: a worker (a Ray actor on another machine) needs no order files"""
        self._pool: ProcessPoolExecutor | None = None
        self._ray: RayPool | None = None
        self._local: _Worker | None = None
        if config.ray is not None:
            self._ray = RayPool(config.ray, config.workers, functools.partial(_Worker, config, self.orders))
        elif config.workers > 1:
            self._pool = ProcessPoolExecutor(config.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_init_worker, initargs=(config, self.orders))
        else:
            self._local = _Worker(config, self.orders)

    def __enter__(self) -> Collector:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._ray is not None:
            self._ray.close()
            self._ray = None

    def collect(self, policy: JointPolicy, seeds: Sequence[int], out: str | Path) -> CollectResult:
        """Run one episode per seed and write them to the bag directory `out` (which must not hold a bag yet)."""
        seeds = [int(seed) for seed in seeds]
        if not seeds:
            raise ValueError("collect() needs at least one seed")
        directory = Path(out)
        try:
            check_output_directory("out", str(directory), new=True)
        except ValueError as error:
            raise BagError(str(error)) from None
        directory.mkdir(parents=True, exist_ok=True)
        n_files = min(self.config.workers, len(seeds))
        share = -(-len(seeds) // n_files)
        tasks = [
            _Task(directory / f"{directory.name}_{i}.mcap", policy, tuple(seeds[i * share : (i + 1) * share]), i * share)
            for i in range(n_files)
            if seeds[i * share : (i + 1) * share]
        ]
        if self._ray is not None:
            results = self._ray.run(tasks)
        elif self._pool is not None:
            with _workers_starting():  # the first collection starts them
                futures = [self._pool.submit(_run_task, task) for task in tasks]
            results = [future.result() for future in futures]
        elif self._local is not None:
            results = [self._local.run(task) for task in tasks]
        else:
            raise BagError("collector is closed")
        infos = [info for info, _, _ in results]
        episodes = [summary for _, summaries, _ in results for summary in summaries]
        write_bag_metadata(directory, infos, {
            "aope.wire_version": str(codec.WIRE_VERSION),
            "aope.orders": self.orders.name,
            "aope.orders_sha256": self.orders.sha256,
            "aope.run": str(self.config.run),
            "aope.seeds": ",".join(map(str, seeds)),
        })
        return CollectResult(directory, infos, episodes, sum(t[0] for *_, t in results), sum(t[1] for *_, t in results))


@dataclass(frozen=True, kw_only=True)
class CollectCommand(CollectorConfig):
    """collect.sh: episodes S … S+N−1 of one policy, written headless to a new bag directory."""

    out: str = option(help="bag directory to create")
    policy: str = option("random:0", help="policy spec of aope_agents.policies.registry")
    episodes: int = option(1, help="number of episodes N")
    seed: int = option(1, help="first seed S")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        episode_seeds(self.seed, self.episodes)
        check_output_directory("--out", self.out, new=True)


def main(argv: list[str] | None = None) -> int:
    try:
        command = parse_config(CollectCommand, argv, "collect.sh", "Headless episodes written to a new bag directory.")
        # the collector's own options only: what the bag's metadata records of the collection
        config = CollectorConfig(**{spec.name: getattr(command, spec.name) for spec in fields(CollectorConfig)})
        policy = resolve(command.policy, config.load_orders())
        with Collector(config) as collector:
            result = collector.collect(policy, episode_seeds(command.seed, command.episodes), command.out)
    except (BagError, ValueError) as error:
        print(f"collect: {error}", file=sys.stderr)
        return 2
    for summary in result.episodes:  # counted from 1 here, from 0 in the bag
        print(episode_line(summary["episode"] + 1, len(result.episodes),
                           EpisodeEnd(summary["seed"], summary["t_end"], summary["decisions"])))
    print(f"wrote {result.directory} ({len(result.files)} file(s), "
          f"{sum(info.message_count for info in result.files)} messages)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
