"""A Ray cluster started on its own, on this machine and on loopback only (scripts/ray_cluster.sh).

    ray_cluster.sh start [--nodes N] [--dir DIR]     a head and N-1 more raylets joined to it; the address is the
                                                     last line printed
    ray_cluster.sh stop [--dir DIR]                  ends exactly the processes `start` started (never `ray stop`,
                                                     which ends every Ray process of the machine)

Every process binds to and advertises 127.0.0.1, with one CPU, a small object store, no dashboard and no usage
statistics. Ray 2.60 turns 127.0.0.1 into the machine's non-loopback address (`resolve_ip_for_localhost`) unless
RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 — and with that set, `ray start --address` refuses to join. So the head is
`ray start --head --block` and each joined raylet is the same `ray._private.node.Node` that `ray start` builds,
given the loopback address as it is (as ray.cluster_utils does). `start` checks that every listening socket of the
cluster is on 127.0.0.0/8 and every node advertises 127.0.0.1, and stops the cluster otherwise.

The cluster uses token authentication with a token of its own, DIR/auth_token: a driver connects with
RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=DIR/auth_token in its environment (`start` prints that line too).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from aope_trainer.data.ray_workers import connect, ray_environment

__all__ = ["LOOPBACK", "cluster_environment", "listening_addresses", "main", "process_tree", "start", "stop"]

LOOPBACK = "127.0.0.1"
OBJECT_STORE_BYTES = 200_000_000
"""Per raylet: the cluster shares the machine with other work."""
_STATE = "cluster.json"
_TOKEN = "auth_token"
_START_TIMEOUT_S = 90.0
_STOP_TIMEOUT_S = 15.0


def cluster_environment(directory: Path) -> dict[str, str]:
    """The environment of every process of the cluster in `directory`, and of a driver that connects to it."""
    return {**os.environ, **ray_environment(LOOPBACK), "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN_PATH": str(directory / _TOKEN)}


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind((LOOPBACK, 0))
        return probe.getsockname()[1]


def _start_time(pid: int) -> str | None:
    """Field 22 of /proc/PID/stat (start time in ticks): a PID with another start time is another process."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def process_tree(pids: list[int]) -> list[int]:
    """The pids and all their living descendants."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parent = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError):
                continue
            children.setdefault(parent, []).append(int(entry.name))
    tree, todo = [], [pid for pid in pids if _start_time(pid) is not None]
    while todo:
        pid = todo.pop()
        tree.append(pid)
        todo += children.get(pid, [])
    return tree


def listening_addresses(pids: list[int]) -> set[str]:
    """The local IP addresses of the TCP sockets listening and the UDP sockets bound in these processes."""
    inodes: set[str] = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd) if fd.is_symlink() else ""
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    addresses: set[str] = set()
    for table, listen_only in (("tcp", True), ("tcp6", True), ("udp", False), ("udp6", False)):
        try:
            rows = Path(f"/proc/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if cols[9] in inodes and (not listen_only or cols[3] == "0A"):
                addresses.add(_decode_ip(cols[1].split(":")[0]))
    return addresses


def _decode_ip(hex_ip: str) -> str:
    raw = bytes.fromhex(hex_ip)
    if len(raw) == 4:
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
    return socket.inet_ntop(socket.AF_INET6, words)


def _is_loopback(ip: str) -> bool:
    return ip.startswith("127.") or ip == "::1" or ip.startswith("::ffff:127.")


def _head_command(port: int, client_port: int, temp_dir: Path) -> list[str]:
    return [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
            f"--node-ip-address={LOOPBACK}", f"--port={port}", f"--ray-client-server-port={client_port}",
            "--num-cpus=1", f"--object-store-memory={OBJECT_STORE_BYTES}", "--include-dashboard=false",
            "--disable-usage-stats", f"--temp-dir={temp_dir}"]


def _raylet_command(address: str) -> list[str]:
    return [sys.executable, "-m", "aope_trainer.data.ray_cluster", "raylet", "--address", address]


def run_raylet(address: str) -> int:
    """One more raylet joined to the head at `address` (what `ray start --address --block` starts), until SIGTERM."""
    import ray._private.node
    import ray._private.parameter

    params = ray._private.parameter.RayParams(
        node_ip_address=LOOPBACK, gcs_address=address, num_cpus=1, object_store_memory=OBJECT_STORE_BYTES,
        include_log_monitor=False, node_manager_port=0, dashboard_agent_listen_port=None)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # exit through atexit, which ends the node's processes
    ray._private.node.Node(params, head=False, shutdown_at_exit=True, spawn_reaper=True)
    while True:
        time.sleep(3600)


def _alive_nodes(address: str) -> list[dict]:
    import ray

    started = connect(address, 1)
    try:
        return [node for node in ray.nodes() if node["Alive"]]
    finally:
        if started:
            ray.shutdown()


def start(nodes: int, directory: Path) -> str:
    """Start the cluster, record its processes in `directory` and return its address (RuntimeError if it fails)."""
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / _STATE).exists():
        raise RuntimeError(f"--dir {directory}: holds a cluster already (stop it first)")
    os.environ.update(cluster_environment(directory))  # this process connects to check the cluster
    token = directory / _TOKEN
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    temp_dir = Path(tempfile.mkdtemp(prefix="aope_ray_", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    address = f"{LOOPBACK}:{_free_port()}"
    state = {"address": address, "temp_dir": str(temp_dir), "processes": []}

    def launch(command: list[str], name: str) -> None:
        log = (directory / f"{name}.log").open("wb")
        process = subprocess.Popen(command, env=cluster_environment(directory), stdout=log, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, start_new_session=True)
        state["processes"].append({"pid": process.pid, "start": _start_time(process.pid), "name": name})
        (directory / _STATE).write_text(json.dumps(state, indent=1))

    try:
        launch(_head_command(int(address.rsplit(":", 1)[1]), _free_port(), temp_dir), "head")
        _wait(lambda: _answers(address), f"the head at {address}")
        for index in range(1, nodes):
            launch(_raylet_command(address), f"raylet{index}")
        _wait(lambda: len(_alive_nodes(address)) == nodes, f"{nodes} nodes")
        _check_loopback(address, [entry["pid"] for entry in state["processes"]])
    except BaseException:
        stop(directory)
        raise
    return address


def _answers(address: str) -> bool:
    host, port = address.rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=1.0).close()
        return True
    except OSError:
        return False


def _wait(ready, what: str) -> None:
    deadline = time.monotonic() + _START_TIMEOUT_S
    while not ready():
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not come up within {_START_TIMEOUT_S:.0f} s")
        time.sleep(0.5)


def _check_loopback(address: str, pids: list[int]) -> None:
    exposed = sorted(ip for ip in listening_addresses(process_tree(pids)) if not _is_loopback(ip))
    advertised = sorted({node["NodeManagerAddress"] for node in _alive_nodes(address)} - {LOOPBACK})
    if exposed or advertised:
        raise RuntimeError(f"the cluster is not held to loopback: sockets on {exposed}, nodes advertise {advertised}")


def stop(directory: Path) -> list[int]:
    """End the processes recorded in `directory` and their descendants (SIGTERM, then SIGKILL); the pids ended."""
    state_file = directory / _STATE
    if not state_file.exists():
        raise RuntimeError(f"--dir {directory}: no cluster recorded there ({_STATE} is missing)")
    state = json.loads(state_file.read_text())
    roots = [entry["pid"] for entry in state["processes"] if _start_time(entry["pid"]) == entry["start"]]
    started = {pid: _start_time(pid) for pid in process_tree(roots)}
    for pid in roots:
        _signal(pid, signal.SIGTERM)
    deadline = time.monotonic() + _STOP_TIMEOUT_S
    while time.monotonic() < deadline and any(_start_time(pid) == start for pid, start in started.items()):
        time.sleep(0.2)
    started.update({pid: _start_time(pid) for pid in process_tree(roots)})  # what they started meanwhile
    for pid, start in started.items():
        if _start_time(pid) == start:
            _signal(pid, signal.SIGKILL)
    shutil.rmtree(state["temp_dir"], ignore_errors=True)
    state_file.unlink()
    return sorted(started)


def _signal(pid: int, signum: int) -> None:
    try:
        os.kill(pid, signum)
    except ProcessLookupError:
        pass


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ray_cluster.sh", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    start_parser = commands.add_parser("start", help="start a cluster; its address is the last line")
    start_parser.add_argument("--nodes", type=int, default=2, help="raylets in all, the head's included")
    stop_parser = commands.add_parser("stop", help="stop the cluster started with this --dir")
    for sub in (start_parser, stop_parser):
        sub.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "aope_ray_cluster",
                         help="where the cluster's pids, token and logs are kept")
    raylet_parser = commands.add_parser("raylet")  # started by `start`, one per joined raylet
    raylet_parser.add_argument("--address", required=True)
    args = parser.parse_args(argv)
    try:
        if args.command == "raylet":
            return run_raylet(args.address)
        if args.command == "stop":
            print(f"ray_cluster: stopped {len(stop(args.dir))} processes")
            return 0
        if args.nodes < 1:
            raise RuntimeError(f"--nodes must be >= 1, got {args.nodes}")
        address = start(args.nodes, args.dir)
    except RuntimeError as error:
        print(f"ray_cluster: {error}", file=sys.stderr)
        return 2
    print(f"export RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH={args.dir.resolve() / _TOKEN}")
    print(address)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
