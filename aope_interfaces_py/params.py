"""What every AOPE node shares: parameters generated from its config dataclass (fields made by
aope_interfaces_py.param_fields.config_field), loopback discovery, spinning."""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import rclpy

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rcl_interfaces.srv import (
    DescribeParameters,
    GetParameters,
    GetParameterTypes,
    ListParameters,
    SetParameters,
    SetParametersAtomically,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter_service import ParameterService
from rclpy.qos import qos_profile_parameters
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

from aope_interfaces_py.allocator import hand_large_blocks_back
from aope_interfaces_py.cli import exit_now
from aope_interfaces_py.param_fields import EXIT_CONFIG, ConfigError

__all__ = [
    "FASTDDS_PROFILES",
    "EXIT_CONFIG",
    "ParameterServer",
    "declare_config",
    "default_discovery_to_localhost",
    "end_process",
    "init_ros",
    "parameter_value",
    "run_node",
    "spin_until_done",
]

FASTDDS_PROFILES = Path(__file__).with_name("fastdds_profiles.xml")
"""The Fast DDS defaults of every AOPE process (the file says why)."""
_SPIN_SLICE_S = 0.05
"""Longest single spin call: the EventsExecutor busy-waits when spun without a timeout (measured: one full core)
and only notices SIGINT/SIGTERM between calls, so this is how long a node takes to see a stop signal."""

C = TypeVar("C")

_PARAMETER_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}


def _descriptor(spec: dataclasses.Field[Any], kind: type) -> ParameterDescriptor:
    meta = spec.metadata
    descriptor = ParameterDescriptor(
        name=spec.name,
        type=_PARAMETER_TYPES[kind],
        description=meta.get("help", ""),
        read_only=not meta.get("dynamic", False),
    )
    low, high = meta.get("min"), meta.get("max")
    if kind is int and (low is not None or high is not None):
        descriptor.integer_range = [IntegerRange(from_value=int(low if low is not None else -(2**62)),
                                                 to_value=int(high if high is not None else 2**62), step=1)]
    elif kind is float and (low is not None or high is not None):
        descriptor.floating_point_range = [FloatingPointRange(from_value=float(low if low is not None else -1e300),
                                                              to_value=float(high if high is not None else 1e300),
                                                              step=0.0)]
    return descriptor


def declare_config(node: Node, cls: type[C]) -> C:
    """Declare one parameter per field of the config dataclass `cls` and return the config they give."""
    values: dict[str, Any] = {}
    for spec in dataclasses.fields(cls):  # type: ignore[arg-type]
        kind = type(spec.default)
        if kind not in _PARAMETER_TYPES:
            raise TypeError(f"{cls.__name__}.{spec.name}: parameter defaults must be bool, int, float or str")
        try:
            parameter = node.declare_parameter(spec.name, spec.default, _descriptor(spec, kind))
        except Exception as error:  # rclpy raises several unrelated types for a bad override
            raise ConfigError(f"parameter '{spec.name}': {error}") from None
        values[spec.name] = parameter_value(spec.name, parameter.value, kind)
    return cls(**values)


def parameter_value(name: str, value: Any, kind: type) -> Any:
    """A parameter's value as the field type (ROS hands an integer where a float was declared as 1)."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, kind):
        raise ConfigError(f"parameter '{name}' must be of type {kind.__name__}, got {value!r}")
    return value


def default_discovery_to_localhost() -> None:
    """Loopback-only discovery unless the user chose otherwise on purpose (STACK.md), and the project's Fast DDS
    profile (FASTDDS_PROFILES: a 50 ms heartbeat, so that acknowledgements come at once) unless the user gave one."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILES))


def init_ros(program: str, argv: list[str] | None, **init_options: Any) -> list[str] | None:
    """The start of every node's main(): loopback discovery by default, large blocks handed back to the system when
    freed (allocator), then rclpy.init with the command line.

    Returns the arguments (program name first), or None after a message on stderr when the command line holds
    anything but ROS arguments (parameters go after --ros-args)."""
    default_discovery_to_localhost()
    hand_large_blocks_back()  # a node runs for days: what it frees of its large blocks goes back to the system
    args = [program, *(sys.argv[1:] if argv is None else argv)]
    extra = remove_ros_args(args)[1:]
    if extra:
        print(f"{program}: unexpected arguments {extra}: parameters go after --ros-args as -p name:=value",
              file=sys.stderr)
        return None
    rclpy.init(args=args, **init_options)
    return args


N = TypeVar("N", bound=Node)


def run_node(program: str, argv: list[str] | None, build: Callable[[list[str]], N], run: Callable[[N], int],
             close: Callable[[N], None]) -> int:
    """The main() of a node: ROS initialised (init_ros), the node built from the arguments and run for its exit
    code; a bad configuration (ValueError, e.g. ConfigError) is one line `<program>: <error>` and EXIT_CONFIG;
    SIGINT/SIGTERM end it with 0; then the node is closed, destroyed, and rclpy shut down."""
    args = init_ros(program, argv)
    if args is None:
        return EXIT_CONFIG
    node: N | None = None
    try:
        node = build(args)
        return run(node)
    except ValueError as error:
        print(f"{program}: {error}", file=sys.stderr)
        return EXIT_CONFIG
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None:
            close(node)
            node.destroy_node()
        rclpy.try_shutdown()


def spin_until_done(node: Node, done: Future | None = None) -> None:
    """Spin `node` on an EventsExecutor (the one that meets our latency figures, STACK.md) until `done` completes;
    SIGINT raises KeyboardInterrupt, SIGTERM ExternalShutdownException.

    Both are raised here, between two spin calls, never inside a callback: the interpreter's default SIGINT
    handler raised KeyboardInterrupt wherever the main thread was, often in a callback, where the executor logged
    it as a FATAL exception with its traceback (seen after Ctrl-C's in the simulator's log)."""
    executor = EventsExecutor()
    executor.add_node(node)
    until = done if done is not None else Future()
    received: list[int] = []
    previous = {number: signal.signal(number, lambda number, frame: received.append(number))
                for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not until.done() and not received:
            # not spin_until_future_complete: rclpy's EventsExecutor (Jazzy) adds a done-callback to the future at
            # each call of it, held until the future completes (tracemalloc: ~25-150 bytes per call, 20 calls a
            # second in every node, 2-13 MB a day); spin_once adds nothing
            executor.spin_once(timeout_sec=_SPIN_SLICE_S)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        executor.remove_node(node)
        executor.shutdown()
    if received:
        raise KeyboardInterrupt if received[0] == signal.SIGINT else ExternalShutdownException()


def end_process(code: int) -> NoReturn:
    """End a node's process with `code` after its main() shut rclpy down (`raise SystemExit(main())`'s stand-in).

    The context is destroyed here, and with it the DDS participant and its shared-memory files; then the process
    ends without the interpreter's teardown, which waited ~0.2 s more for Fast DDS's static objects (measured),
    and a launch waited for that in each of its nodes."""
    rclpy.utilities.get_default_context().destroy()
    exit_now(code)


_SERVICES = (
    (DescribeParameters, "describe_parameters", "_describe_parameters_callback"),
    (GetParameters, "get_parameters", "_get_parameters_callback"),
    (GetParameterTypes, "get_parameter_types", "_get_parameter_types_callback"),
    (ListParameters, "list_parameters", "_list_parameters_callback"),
    (SetParameters, "set_parameters", "_set_parameters_callback"),
    (SetParametersAtomically, "set_parameters_atomically", "_set_parameters_atomically_callback"),
)
"""rclpy's six parameter services: type, name under the node, ParameterService method that answers."""


class _ServiceOf(ParameterService):
    """rclpy's answers about `owner`'s parameters, on services that `host` offers under `owner`'s name."""

    def __init__(self, owner: Node, host: Node, group: MutuallyExclusiveCallbackGroup) -> None:
        # not super().__init__(): that would create the services on `owner`, spun by its own executor
        self._node_weak_ref = weakref.ref(owner)
        base = owner.get_fully_qualified_name()
        for service_type, leaf, answer in _SERVICES:
            host.create_service(service_type, f"{base}/{leaf}", getattr(self, answer),
                                qos_profile=qos_profile_parameters, callback_group=group)


class ParameterServer:
    """The parameter services of `node` (created with start_parameter_services=False) in a callback group and on
    an executor thread of their own, so that an on-set callback that checks a new value thoroughly (reads a file,
    loads a checkpoint) never holds up the node's other callbacks; the services keep the node's names
    (<node>/set_parameters, …). close() before destroying the node."""

    def __init__(self, node: Node) -> None:
        self._host = Node(f"{node.get_name()}_parameters", namespace=node.get_namespace(), context=node.context,
                          enable_rosout=False, start_parameter_services=False)
        _ServiceOf(node, self._host, MutuallyExclusiveCallbackGroup())
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(self._host)
        self._thread = threading.Thread(target=self._spin, name=f"{node.get_name()}-parameters", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except ExternalShutdownException:  # SIGTERM shut the context down: nothing left to serve
            pass

    def close(self) -> None:
        self._executor.shutdown(timeout_sec=_SPIN_SLICE_S)
        self._thread.join(timeout=_SPIN_SLICE_S)
        self._host.destroy_node()
