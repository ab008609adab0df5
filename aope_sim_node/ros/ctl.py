"""Small stand-ins for the ros2 CLI (not installable here): list topics, echo decoded messages, get/set parameters,
and ask a serving simulator node for episodes.

    scripts/aope_ctl.sh topics                         topics with types and publisher/subscriber counts
    scripts/aope_ctl.sh echo /aope/sim/episode_end -n 1   N messages, decoded with aope_interfaces_py.codec
    scripts/aope_ctl.sh param list /aope/pc
    scripts/aope_ctl.sh param get /aope/pc policy
    scripts/aope_ctl.sh param set /aope/pc policy random:3
    scripts/aope_ctl.sh run-episodes 1 2 3             (launch.sh --serve) one episode per seed; a line per end
    scripts/aope_ctl.sh run-episodes 1 2 3 --json      ... each end as a JSON line (its episode_end message)
    scripts/aope_ctl.sh status [--watch]               the deployment's nodes as one table, from their health
    scripts/aope_ctl.sh --instance /cell2 param get pc policy

Names: a full name is used as given, except that with --instance one under /aope (or /clock) is taken inside
the instance; a short name is relative to <instance>/aope ('pc', 'sim/episode_end'; 'clock' is <instance>/clock).
With --instance, `topics` lists the instance's topics only. Values given to `param set` are parsed like
`-p name:=value` (YAML: 3 is an integer, 0.5 a float, true a bool).
`status` listens to the instance's diagnostics topic (every node reports its health once a second,
aope_interfaces_py.health) and prints one row per node and deployment (run id): level (STALE once a node has not
reported for 3 s: it ended), policy, decisions, latency p50/p99 over the last 10 s, rejected, re-sent, fallback (an
agent's: the simulator's count of the decisions it answered for it), restarts, the report's age and message.
Exit codes: 0 done, 1 nothing received / refused / not found in time, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import array
import dataclasses
import importlib
import json
import os
import secrets
import sys
import time
from typing import Any

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, get_parameter_value, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile
from rclpy.task import Future
from diagnostic_msgs.msg import DiagnosticArray

from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_interfaces_py.cli import silence_closed_stdout
from aope_interfaces_py.diagnostics import UnitStatus, read_statuses
from aope_interfaces_py.health import (DECISIONS, FALLBACK, HEALTH_PERIOD_S, LATENCY_P50, LATENCY_P99, POLICY,
                                       REJECTED, RESENT, RESTARTS, RUN, fallback_key)
from aope_interfaces_py.codec import (
    CodecError,
    EpisodeEndMsg,
    RunEpisodesMsg,
    decode,
    decode_any,
    encode_serialized,
    message_types,
)
from aope_interfaces_py.params import default_discovery_to_localhost
from aope_interfaces_py.qos import COMMAND_QOS, DIAGNOSTICS_QOS, EPISODE_QOS, PROFILES
from aope_interfaces_py.ros_messages import with_type_support
from aope_interfaces_py.topics import CLOCK_TYPE, FLOAT64_MULTI_ARRAY_TYPE, RECORDER_NODE, SIM_NODE, Topics, agent_node_name
from aope_sim_node.sim.contract import EpisodeEnd, episode_line, episode_seeds

__all__ = ["main"]

_SPIN_SLICE_S = 0.1


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aope_ctl.sh", description=__doc__.split("\n\n")[0])
    parser.add_argument("--instance", default="", help="instance namespace of the deployment (default none)")
    commands = parser.add_subparsers(dest="command", required=True)
    topics = commands.add_parser("topics", help="list the topics in the ROS graph")
    topics.add_argument("--wait-s", type=float, default=5.0,
                        help="longest discovery time: listing starts once the graph is 1 s unchanged (default 5)")
    echo = commands.add_parser("echo", help="print N decoded messages of a topic")
    echo.add_argument("topic")
    echo.add_argument("-n", "--count", type=int, default=1, help="messages to print (default 1)")
    echo.add_argument("--timeout-s", type=float, default=30.0, help="give up after this long (default 30)")
    echo.add_argument("--full", action="store_true", help="print arrays in full (default: first values)")
    param = commands.add_parser("param", help="list, get or set a node's parameters")
    param.add_argument("action", choices=("list", "get", "set"))
    param.add_argument("node", help="node name, e.g. /aope/pc or pc")
    param.add_argument("name", nargs="?")
    param.add_argument("value", nargs="?")
    param.add_argument("--timeout-s", type=float, default=10.0, help="wait this long for the node (default 10)")
    run = commands.add_parser("run-episodes", help="ask a serving simulator node (launch.sh --serve) for one episode "
                                                   "per seed and print each episode's end")
    run.add_argument("seeds", type=int, nargs="+", metavar="SEED")
    run.add_argument("--timeout-s", type=float, default=600.0,
                     help="give up when the episodes have not ended after this long (default 600)")
    run.add_argument("--json", action="store_true",
                     help="print each end as its episode_end message in JSON (default: a line like launch.sh's)")
    status = commands.add_parser("status", help="the deployment's nodes as one table, from their health reports")
    status.add_argument("--watch", action="store_true", help="refresh the table every second until Ctrl-C")
    status.add_argument("--timeout-s", type=float, default=10.0,
                        help="give up when no node reported within this long (default 10)")
    return parser


def _full_name(name: str, topics: Topics) -> str:
    """A node or topic name as the user gave it, inside the instance of `topics` (see the module docstring)."""
    plain = Topics("")
    if name.startswith("/"):
        inside = name == plain.clock or name.startswith(f"{plain.node_namespace}/")
        return topics.instance + name if inside else name
    return topics.clock if f"/{name}" == plain.clock else f"{topics.node_namespace}/{name}"


def _spin_until(executor: EventsExecutor, done: Future, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done.done() and time.monotonic() < deadline:
        executor.spin_until_future_complete(done, timeout_sec=min(_SPIN_SLICE_S, deadline - time.monotonic()))
    return done.done()


def _jsonable(value: Any, full: bool) -> Any:
    if isinstance(value, np.ndarray):
        values = value.tolist()
        return values if full or value.size <= 8 else [*values[:8], f"... ({value.size} values)"]
    if isinstance(value, dict):
        return {key: _jsonable(item, full) for key, item in value.items()}
    if isinstance(value, (tuple, list)):
        return [_jsonable(item, full) for item in value]
    if hasattr(value, "item"):
        return value.item()
    return value


def _decoded_json(message: Any, full: bool) -> str:
    """One AOPE message as a JSON line: its kind and fields (long arrays shortened unless `full`)."""
    try:
        decoded = decode_any(message)
    except CodecError as error:
        return json.dumps({"error": str(error)})
    fields = {f.name: _jsonable(getattr(decoded, f.name), full) for f in dataclasses.fields(decoded)}
    return json.dumps({"msg": decoded.KIND, **fields})


def _list_topics(node: Node, executor: EventsExecutor, wait_s: float, instance: str) -> int:
    # discovery has no end signal when listing everything: participants show up one by one over about 1.5 s,
    # so list once another node's topics appeared, 2 s have passed and the graph stayed unchanged for 1 s
    own = {name for name, _ in node.get_topic_names_and_types()}
    started = time.monotonic()
    seen: list[tuple[str, list[str]]] = []
    stable_since = started
    while time.monotonic() < started + wait_s:
        _spin_until(executor, Future(), _SPIN_SLICE_S)
        now_seen = sorted(node.get_topic_names_and_types())
        now = time.monotonic()
        if now_seen != seen:
            seen, stable_since = now_seen, now
        elif any(name not in own for name, _ in seen) and now - started >= 2.0 and now - stable_since >= 1.0:
            break
    for name, types in seen:
        if instance and not name.startswith(f"{instance}/"):
            continue
        print(f"{name}  [{', '.join(types)}]  publishers {node.count_publishers(name)}, subscribers "
              f"{node.count_subscribers(name)}")
    return 0


def _fields(value: Any) -> Any:
    """A ROS message of any type as plain JSON values, field by field (a byte as its number)."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: _fields(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, (bytes, bytearray)):
        return value[0] if len(value) == 1 else list(value)
    if isinstance(value, (list, tuple, np.ndarray, array.array)):
        return [_fields(item) for item in value]
    return value


def _message_class(type_name: str) -> Any:
    """The rclpy class of a ROS type name such as 'visualization_msgs/msg/MarkerArray'."""
    package, _, name = type_name.split("/")
    return with_type_support(getattr(importlib.import_module(f"{package}.msg"), name))


def _echo(node: Node, executor: EventsExecutor, topic: str, count: int, timeout_s: float, full: bool,
          topics: Topics) -> int:
    spec = next((t for t in topics.all() if t.name == topic), None)
    qos: QoSProfile = PROFILES[spec.qos] if spec is not None else EPISODE_QOS
    type_name = spec.type_name if spec is not None else FLOAT64_MULTI_ARRAY_TYPE
    done: Future = Future()
    received = 0

    def on_message(message: Any) -> None:
        nonlocal received
        if type_name == CLOCK_TYPE:
            text = json.dumps({"clock_ns": message.clock.sec * 1_000_000_000 + message.clock.nanosec})
        elif type_name == FLOAT64_MULTI_ARRAY_TYPE:
            text = _decoded_json(message, full)
        else:  # the scene, the unit statuses, the nodes' health: every field
            text = json.dumps(_fields(message))
        print(text, flush=True)
        received += 1
        if received >= count:
            done.set_result(True)

    node.create_subscription(message_types()[0] if type_name == FLOAT64_MULTI_ARRAY_TYPE else
                             _message_class(type_name), topic, on_message, qos)
    if not _spin_until(executor, done, timeout_s):
        print(f"aope_ctl: {received} of {count} messages on {topic} within {timeout_s} s", file=sys.stderr)
        return 1
    return 0


def _run_episodes(node: Node, executor: EventsExecutor, seeds: list[int], timeout_s: float, topics: Topics,
                  as_json: bool) -> int:
    float_array = message_types()[0]
    publisher = node.create_publisher(float_array, topics.run_episodes, COMMAND_QOS)
    expected = list(seeds)
    ended: list[int] = []
    done: Future = Future()

    def on_end(message: Any) -> None:
        # the ends of these seeds in their order; a serving node may run other requests' episodes in between
        try:
            end = decode(message, EpisodeEndMsg)
        except CodecError as error:
            print(f"aope_ctl: {topics.episode_end}: {error}", file=sys.stderr)
            return
        if len(ended) < len(expected) and end.seed == expected[len(ended)]:
            ended.append(end.seed)
            line = (_decoded_json(message, full=False) if as_json else
                    episode_line(len(ended), len(expected), EpisodeEnd(end.seed, end.t_end, end.decisions)))
            print(line, flush=True)
            if len(ended) == len(expected):
                done.set_result(True)

    ends = node.create_subscription(float_array, topics.episode_end, on_end, EPISODE_QOS)
    deadline = time.monotonic() + timeout_s
    # matched both ways before asking, so that neither the request nor the first end is lost to discovery
    while (publisher.get_subscription_count() == 0 or ends.get_publisher_count() == 0) and time.monotonic() < deadline:
        _spin_until(executor, Future(), _SPIN_SLICE_S)
    if publisher.get_subscription_count() == 0 or ends.get_publisher_count() == 0:
        print(f"aope_ctl: no simulator node on {topics.run_episodes} within {timeout_s} s (is launch.sh --serve "
              "running, with the same ROS_DOMAIN_ID and --instance?)", file=sys.stderr)
        return 1
    request = encode_serialized(RunEpisodesMsg(request_id=secrets.randbelow(2**31), seeds=tuple(seeds)))
    publisher.publish(request)
    node.create_timer(RunEpisodesMsg.REPEAT_S, lambda: publisher.publish(request))
    if not _spin_until(executor, done, max(0.0, deadline - time.monotonic())):
        print(f"aope_ctl: {len(ended)} of {len(expected)} episodes ended within {timeout_s} s (seeds {expected}; "
              "the simulator's log says why)", file=sys.stderr)
        return 1
    return 0


_STALE_S = 3 * HEALTH_PERIOD_S
"""A node whose last report is older than this has ended (or hangs): its row says STALE."""
_COLUMNS = (("NODE", None), ("RUN", RUN), ("LEVEL", None), ("POLICY", POLICY), ("DECISIONS", DECISIONS),
            ("P50 MS", LATENCY_P50), ("P99 MS", LATENCY_P99), ("REJECTED", REJECTED), ("RESENT", RESENT),
            ("FALLBACK", FALLBACK), ("RESTARTS", RESTARTS), ("AGE S", None), ("MESSAGE", None))
_ROW_ORDER = [SIM_NODE, *(agent_node_name(agent) for agent in AgentId), RECORDER_NODE]
_ROLES = {agent_node_name(agent): AGENT_NAMES[agent] for agent in AgentId}


def _status_table(reports: dict[tuple[str, str], tuple[float, UnitStatus]], now_s: float) -> list[str]:
    """The table of the latest report of each (run, node), received at a monotonic time: the nodes of a run in
    their order (simulator, agents, recorder; a recorder, which has no run, after them)."""
    fallback = {run: status.values for (run, name), (_, status) in reports.items()
                if name.rsplit("/", 1)[-1] == SIM_NODE}

    def order(key: tuple[str, str]) -> tuple[bool, str, int, str]:
        run, name = key
        short = name.rsplit("/", 1)[-1]
        return (not run, run, _ROW_ORDER.index(short) if short in _ROW_ORDER else len(_ROW_ORDER), name)

    rows = []
    for run, name in sorted(reports, key=order):
        received_s, status = reports[run, name]
        age_s = now_s - received_s
        values = dict(status.values)
        role = _ROLES.get(name.rsplit("/", 1)[-1])
        if role is not None and run in fallback:
            values.setdefault(FALLBACK, fallback[run].get(fallback_key(role), "-"))
        cells = {"NODE": name, "LEVEL": "STALE" if age_s > _STALE_S else status.level.name, "AGE S": f"{age_s:.1f}",
                 "MESSAGE": status.message}
        rows.append([cells.get(title, values.get(key or "", "-")) for title, key in _COLUMNS])
    titles = [title for title, _ in _COLUMNS]
    widths = [max(len(title), *(len(row[i]) for row in rows)) for i, title in enumerate(titles)]
    return ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in [titles, *rows]]


def _status(node: Node, executor: EventsExecutor, topics: Topics, watch: bool, timeout_s: float) -> int:
    reports: dict[tuple[str, str], tuple[float, UnitStatus]] = {}
    first: Future = Future()

    def on_health(message: Any) -> None:
        received_s = time.monotonic()
        for status in read_statuses(message)[1]:
            reports[status.values.get(RUN, ""), status.name] = (received_s, status)
        if not first.done():
            first.set_result(True)

    node.create_subscription(with_type_support(DiagnosticArray), topics.diagnostics, on_health, DIAGNOSTICS_QOS)
    if not _spin_until(executor, first, timeout_s):
        print(f"aope_ctl: no health report on {topics.diagnostics} within {timeout_s} s (is a deployment running, "
              "with the same ROS_DOMAIN_ID and --instance?)", file=sys.stderr)
        return 1
    clear = watch and sys.stdout.isatty()
    while True:
        _spin_until(executor, Future(), HEALTH_PERIOD_S + 0.2)  # every node reports once a second
        table = _status_table(reports, time.monotonic())
        if clear:
            print("\x1b[H\x1b[2J", end="")
        print(("\n" if watch and not clear else "") + "\n".join(table), flush=True)
        if not watch:
            return 0


def _answered(executor: EventsExecutor, future: Future, args: argparse.Namespace) -> bool:
    """Whether the node answered the parameter request within --timeout-s (if not, says so)."""
    if _spin_until(executor, future, args.timeout_s):
        return True
    print(f"aope_ctl: {args.node} did not answer 'param {args.action}' within {args.timeout_s} s (--timeout-s)",
          file=sys.stderr)
    return False


def _param(node: Node, executor: EventsExecutor, args: argparse.Namespace) -> int:
    client = AsyncParameterClient(node, args.node)
    deadline = time.monotonic() + args.timeout_s
    while not client.services_are_ready() and time.monotonic() < deadline:
        _spin_until(executor, Future(), _SPIN_SLICE_S)  # discovery of the node's services
    if not client.services_are_ready():
        print(f"aope_ctl: node {args.node} has no parameter services within {args.timeout_s} s", file=sys.stderr)
        return 1
    if args.action == "list":
        future = client.list_parameters()
        if not _answered(executor, future, args):
            return 1
        for name in sorted(future.result().result.names):
            print(name)
        return 0
    if not args.name:
        print("aope_ctl: param get/set needs a parameter name", file=sys.stderr)
        return 2
    if args.action == "get":
        future = client.get_parameters([args.name])
        if not _answered(executor, future, args):
            return 1
        values = future.result().values
        if not values or values[0].type == 0:
            print(f"aope_ctl: node {args.node} has no parameter {args.name!r}", file=sys.stderr)
            return 1
        print(json.dumps(parameter_value_to_python(values[0])))
        return 0
    if args.value is None:
        print("aope_ctl: param set needs a value", file=sys.stderr)
        return 2
    value = parameter_value_to_python(get_parameter_value(args.value))
    current = client.get_parameters([args.name])
    if _spin_until(executor, current, args.timeout_s) and current.result().values:
        if isinstance(parameter_value_to_python(current.result().values[0]), float) and type(value) is int:
            value = float(value)  # '0' for a double parameter means 0.0
    future = client.set_parameters([Parameter(args.name, value=value)])
    if not _answered(executor, future, args):
        return 1
    result = future.result().results[0]
    if not result.successful:
        print(f"aope_ctl: {args.node} refused {args.name}={args.value}: {result.reason}", file=sys.stderr)
        return 1
    print(f"{args.node}: {args.name} = {json.dumps(value)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        topics = Topics(args.instance)
        if args.command == "run-episodes":
            for seed in args.seeds:
                episode_seeds(seed, 1, "SEED")
    except ValueError as error:
        print(f"aope_ctl: {error}", file=sys.stderr)
        return 2
    for name in ("topic", "node"):
        if getattr(args, name, None):
            setattr(args, name, _full_name(getattr(args, name), topics))
    default_discovery_to_localhost()
    rclpy.init(args=["aope_ctl"])
    node: Node | None = None
    try:
        node = Node(f"aope_ctl_{os.getpid()}", enable_rosout=False, start_parameter_services=False)
        executor = EventsExecutor()
        executor.add_node(node)
        if args.command == "topics":
            code = _list_topics(node, executor, args.wait_s, topics.instance)
        elif args.command == "echo":
            code = _echo(node, executor, args.topic, args.count, args.timeout_s, args.full, topics)
        elif args.command == "run-episodes":
            code = _run_episodes(node, executor, args.seeds, args.timeout_s, topics, args.json)
        elif args.command == "status":
            code = _status(node, executor, topics, args.watch, args.timeout_s)
        else:
            code = _param(node, executor, args)
        sys.stdout.flush()  # here, where a closed pipe is caught, not at the interpreter's exit
        return code
    except BrokenPipeError:  # e.g. `aope_ctl.sh topics | head`: the reader has all it wanted
        silence_closed_stdout()
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
