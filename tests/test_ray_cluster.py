"""Ray on a cluster started on its own (scripts/ray_cluster.sh): a head and a second raylet on loopback, whose
workers find no order files; train.sh and evaluate.sh with --ray ADDRESS give what local runs give, and stopping
the cluster leaves none of its processes behind. Nothing here sends traffic to any address but loopback."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

from aope_trainer.train.log import read_log
from test_train import REPO_ROOT, run, script, train, without_timing

def unused_loopback_port() -> int:
    """A loopback port where nothing listens (above 1023: Ray refuses lower ports before it tries to connect)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def evaluate(json_path: Path, *args: object, env: dict[str, str] | None = None) -> dict:
    run("evaluate", "--orders", "LM", "--episodes", 6, "--seed", 11, "--jobs", 2, "--no-progress",
        "--json", json_path, *args, env=env)
    return json.loads(json_path.read_text())


def makespans(result: dict) -> list[tuple[int, float]]:
    return [(episode["seed"], episode["makespan_s"]) for episode in result["episodes"]]


def listening_sockets(pids: list[int]) -> list[str]:
    """The local addresses `ss` (an independent reader) shows listening or bound in these processes."""
    lines = subprocess.run(["ss", "-Htulnp"], capture_output=True, text=True, check=True).stdout.splitlines()
    return [line.split()[4] for line in lines if any(f"pid={pid}," in line for pid in pids)]


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_an_address_where_no_cluster_answers_is_one_line_and_exit_2(tmp_path: Path, command: str) -> None:
    args = (["--framework", "cdsc", "--orders", "LM", "--preset", "tiny", "--iterations", 1, "--out", tmp_path / "run"]
            if command == "train" else ["--orders", "LM", "--policy", "random:0", "--episodes", 2])
    unreachable = f"127.0.0.1:{unused_loopback_port()}"
    started = time.monotonic()
    result = run(command, *args, "--ray", unreachable, expect=2, timeout=90)
    assert time.monotonic() - started < 10
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and unreachable in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "run").exists()


def test_train_and_evaluate_on_a_cluster_give_the_local_results(tmp_path: Path) -> None:
    from aope_trainer.data.ray_cluster import process_tree

    cluster_dir = tmp_path / "cluster"
    # the cluster's workers find no order data: the order set must travel with the tasks
    cluster_env = {**os.environ, "AOPE_ORDER_DIR": str(tmp_path / "no_order_data")}
    started = subprocess.run(script("ray_cluster", "start", "--nodes", 2, "--dir", cluster_dir), cwd=REPO_ROOT,
                             capture_output=True, text=True, timeout=120, env=cluster_env)
    state = json.loads((cluster_dir / "cluster.json").read_text()) if started.returncode == 0 else None
    try:
        assert started.returncode == 0, started.stdout + started.stderr
        address = started.stdout.splitlines()[-1]
        assert address.startswith("127.0.0.1:")
        pids = process_tree([entry["pid"] for entry in state["processes"]])
        addresses = listening_sockets(pids)
        assert addresses and all(a.startswith(("127.", "[::ffff:127.", "[::1]")) for a in addresses), addresses
        driver_env = {**os.environ, "RAY_AUTH_MODE": "token",
                      "RAY_AUTH_TOKEN_PATH": str(cluster_dir / "auth_token")}

        local, on_cluster = tmp_path / "local", tmp_path / "on_cluster"
        train(local, "--workers", 2, iterations=2)
        train(on_cluster, "--workers", 2, "--ray", address, iterations=2, env=driver_env)
        assert without_timing(read_log(on_cluster / "log.csv")) == without_timing(read_log(local / "log.csv"))

        policy = ("--policy", f"ckpt:{local}")  # the weights travel with the tasks too
        local_result = evaluate(tmp_path / "local.json", *policy)
        cluster_result = evaluate(tmp_path / "cluster.json", *policy, "--ray", address, env=driver_env)
        assert makespans(cluster_result) == makespans(local_result)
    finally:
        if state is not None:
            subprocess.run(script("ray_cluster", "stop", "--dir", cluster_dir), cwd=REPO_ROOT, timeout=60, check=True)
    assert process_tree([entry["pid"] for entry in state["processes"]]) == []
    assert not any(Path(f"/proc/{pid}").exists() for pid in pids)
