"""The process that starts a deployment's nodes: it imports a node's module once and forks each node from it.

Five interpreters that each import numpy, rclpy and our modules cost ~0.3 s of CPU apiece, on two cores the
larger part of a launch's start-up (measured); forked from one process that imported them, a node starts
with its rclpy.init. The nodes stay five processes of their own (own session, own log, own DDS participant).

The server is a separate, clean process — no thread, no ROS context, no thread pool started — because forking
a process that holds any of them (a test's interpreter, a trainer) is unsafe. It is started by ForkServer in
the supervisor; each started node is a NodeProcess with Popen's interface (pid, poll, wait, send_signal,
returncode). The server dies with the supervisor, and its nodes with it (SIGTERM).

Protocol, one JSON object per line: supervisor → server `{"name", "module", "argv", "log"}`; server → supervisor
`{"started": pid}` (or `{"refused": reason}`) for each request, in order, and `{"exited": pid, "code": c}` (Popen's returncode: negative
for a signal) when a node ends. The server ends when its stdin is closed and every node has ended; a node whose
end it could not report (the server itself was killed) is `lost`.
"""

from __future__ import annotations

import ctypes
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, NoReturn

from aope_interfaces_py.cli import exit_now

__all__ = ["ForkServer", "ForkServerError", "NodeProcess", "children", "launched_nodes", "process_name"]

_PR_SET_NAME = 15
_PR_SET_PDEATHSIG = 1
_LOST = -int(signal.SIGKILL)
"""The returncode given to a node whose end the server could not report (NodeProcess.lost says so)."""
_PROCESS_NAME_BYTES = 15
"""The kernel keeps 15 bytes of a process name (comm)."""


def children(pid: int) -> list[int]:
    """The PIDs of a process's children (none once it has ended)."""
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def launched_nodes(supervisor_pid: int) -> list[int]:
    """The node processes of a supervisor (launch.sh): the children of its fork server."""
    return [node for server in children(supervisor_pid) for node in children(server)]


def process_name(name: str) -> str:
    """The process name of node `name` (what ps and top show): aope-`name`."""
    return f"aope-{name}"


_libc = ctypes.CDLL(None, use_errno=True)


def die_with_parent() -> None:
    """SIGTERM to this process when its parent dies, so that no node outlives its supervisor."""
    _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


class _Lines:
    """Complete lines from a raw file descriptor read without blocking (select says when)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._pending = b""
        self.closed = False

    def read(self) -> list[dict[str, Any]]:
        chunk = os.read(self.fd, 65536)
        if not chunk:
            self.closed = True
        *lines, self._pending = (self._pending + chunk).split(b"\n")
        return [json.loads(line) for line in lines]


class ForkServerError(RuntimeError):
    """A node the fork server could not start (its module does not import), or the server itself ended."""


def _write(fd: int, message: dict[str, Any]) -> None:
    os.write(fd, json.dumps(message).encode() + b"\n")


class NodeProcess:
    """A node started by the fork server, with the part of subprocess.Popen's interface a supervisor uses."""

    def __init__(self, server: ForkServer, pid: int) -> None:
        self.server = server
        self.pid = pid

    @property
    def returncode(self) -> int | None:
        return self.server.codes.get(self.pid)

    @property
    def lost(self) -> bool:
        """The server ended before reporting this node's end: its returncode says nothing about how it ended."""
        return self.pid in self.server.lost

    def poll(self) -> int | None:
        if self.returncode is None:
            self.server.wait_for_reports(0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(f"node pid {self.pid}", timeout or 0.0)
            self.server.wait_for_reports(left)
        return self.returncode

    def send_signal(self, number: int) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, number)
            except ProcessLookupError:  # ended, its report on the way
                pass


class ForkServer:
    """The supervisor's side: starts the server process and asks it for nodes."""

    def __init__(self, env: dict[str, str], log_path: Path) -> None:
        with log_path.open("wb") as log:
            self._popen = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                           stdout=subprocess.PIPE, stderr=log, env=env, start_new_session=True,
                                           preexec_fn=die_with_parent)
        assert self._popen.stdin is not None and self._popen.stdout is not None
        self._requests = self._popen.stdin
        self._reports = _Lines(self._popen.stdout.fileno())
        self._pids: list[int] = []
        self._unclaimed: list[int | str] = []
        """Answers to start requests that start() has not returned yet: a pid, or why the node did not start."""
        self.codes: dict[int, int] = {}
        """Exit code of each node that ended, by pid."""
        self.lost: set[int] = set()
        """The nodes whose end the server did not report."""
        self.log_path = log_path

    def start(self, name: str, module: str, argv: list[str], log_path: Path) -> NodeProcess:
        """Fork node `name` (its process name: process_name(name)), which runs `module`.main(argv) with its output in
        `log_path` (there, empty, at once)."""
        log_path.write_bytes(b"")
        request = {"name": name, "module": module, "argv": argv, "log": str(log_path)}
        try:
            self._requests.write(json.dumps(request).encode() + b"\n")
            self._requests.flush()
        except BrokenPipeError:
            self.wait_for_reports(None)  # its end, then the check below
        while not self._unclaimed:
            if self._reports.closed:
                raise ForkServerError(f"the fork server ended before starting {name}: see {self.log_path}")
            self.wait_for_reports(None)
        answer = self._unclaimed.pop(0)
        if isinstance(answer, str):
            raise ForkServerError(f"cannot start {name}: {answer}")
        return NodeProcess(self, answer)

    def wait_for_reports(self, timeout_s: float | None) -> None:
        """Take the server's reports that arrive within `timeout_s` (None: until one arrives)."""
        if self._reports.closed:
            return
        if select.select([self._reports.fd], [], [], timeout_s)[0]:
            for report in self._reports.read():
                if "started" in report:
                    self._pids.append(report["started"])
                    self._unclaimed.append(report["started"])
                elif "refused" in report:
                    self._unclaimed.append(report["refused"])
                else:
                    self.codes[report["exited"]] = report["code"]
        if self._reports.closed:  # the server ended; so did its nodes (SIGTERM), or they were reported
            self._popen.wait()
            for pid in self._pids:
                if pid not in self.codes:
                    self.codes[pid] = _LOST
                    self.lost.add(pid)

    def close(self) -> None:
        """After every node handed out has ended: the server ends too. A node it started that start() never handed
        out (the supervisor was stopped while asking for it) gets SIGTERM here: the server would wait for it."""
        self._requests.close()
        while True:
            for answer in self._unclaimed:
                if isinstance(answer, int):
                    NodeProcess(self, answer).send_signal(signal.SIGTERM)
            self._unclaimed.clear()
            if self._reports.closed:
                break
            self.wait_for_reports(None)
        self._popen.stdout.close()  # type: ignore[union-attr]


def _run_node(request: dict[str, Any], module: Any, inherited: list[int], server: int) -> NoReturn:
    """In the forked child: the node's own session, log and signal handlers, then its main()."""
    code = 1
    try:
        os.setsid()
        die_with_parent()
        if os.getppid() != server:  # the server ended before the death signal was set: so does this node
            os._exit(1)
        _libc.prctl(_PR_SET_NAME, process_name(request["name"]).encode()[:_PROCESS_NAME_BYTES])
        for fd in inherited:
            os.close(fd)
        log = os.open(request["log"], os.O_WRONLY | os.O_APPEND)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(null)
        os.close(log)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for number in (signal.SIGTERM, signal.SIGCHLD):
            signal.signal(number, signal.SIG_DFL)
        sys.argv = [module.__name__, *request["argv"]]
        code = module.main(request["argv"])
        from aope_interfaces_py.params import end_process  # loaded with the node's module: no import cost
        end_process(code)
    except SystemExit as exit_request:
        code = exit_request.code if isinstance(exit_request.code, int) else 1
    except KeyboardInterrupt:  # SIGINT before the node's own handling began: a stop all the same
        code = 0
    except BaseException:
        traceback.print_exc()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def serve() -> None:
    """The server's loop: fork a node per request, report each node's end; until stdin closes and no node runs."""
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor stops the nodes; the server waits for them
    requests = _Lines(0)
    server = os.getpid()
    children: dict[int, int] = {}
    """pid of each running node by its pidfd"""
    while not requests.closed or children:
        watched = ([] if requests.closed else [requests.fd]) + list(children)
        for fd in select.select(watched, [], [])[0]:
            if fd == requests.fd:
                for request in requests.read():
                    try:
                        module = importlib.import_module(request["module"])
                    except Exception as error:  # a broken install: said to the supervisor, the other nodes run on
                        _write(1, {"refused": f"module {request['module']}: {type(error).__name__}: {error}"})
                        continue
                    pid = os.fork()
                    if pid == 0:
                        _run_node(request, module, list(children), server)
                    children[os.pidfd_open(pid)] = pid
                    _write(1, {"started": pid})
            else:
                pid = children.pop(fd)
                os.close(fd)
                _, status = os.waitpid(pid, 0)
                _write(1, {"exited": pid, "code": os.waitstatus_to_exitcode(status)})


if __name__ == "__main__":
    serve()
    exit_now(0)  # without the interpreter's teardown of what the nodes' modules loaded (~0.1 s)
