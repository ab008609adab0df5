"""Smoke runs of the headless commands as real processes (scripts/*.sh), checked against the shared traces and
against in-process runs; and the compiled core's built-in fast path against the Python-called path."""

from __future__ import annotations

import gzip
import json
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from aope_sim_node.sim.orders import load_orders
from aope_interfaces_py.cli import option, parse_config
from aope_agents.rollout.headless import EpisodeRunner

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_VECTORS = REPO_ROOT.parent / "shared" / "vectors"
TOLERANCE = 1e-9


def run_script(name: str, *args: str | Path, expect_ok: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(["bash", str(REPO_ROOT / "scripts" / f"{name}.sh"), *map(str, args), *(
        ["--no-progress"] if name in ("evaluate", "rule_sweep") else [])], cwd=REPO_ROOT, capture_output=True,
        text=True, timeout=300)
    if expect_ok:
        assert result.returncode == 0, result.stderr
    return result


def assert_json_close(ours: Any, theirs: Any, where: str) -> None:
    """Equal as JSON, floats to TOLERANCE."""
    if isinstance(theirs, dict):
        assert isinstance(ours, dict), where
        assert ours.keys() == theirs.keys(), f"{where}: keys {list(ours)} vs {list(theirs)}"
        for key in theirs:
            assert_json_close(ours[key], theirs[key], f"{where}.{key}")
    elif isinstance(theirs, list):
        assert isinstance(ours, list), where
        assert len(ours) == len(theirs), f"{where}: lengths {len(ours)} vs {len(theirs)}"
        if theirs and all(isinstance(v, (int, float)) for v in theirs):
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=TOLERANCE, err_msg=where)
        else:
            for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
                assert_json_close(a, b, f"{where}[{i}]")
    elif isinstance(theirs, float) or isinstance(ours, float):
        assert abs(ours - theirs) <= TOLERANCE, f"{where}: {ours} vs {theirs}"
    else:
        assert ours == theirs, f"{where}: {ours!r} vs {theirs!r}"


def read_lines(path: Path) -> list[dict[str, Any]]:
    with gzip.open(path, "rt") as stream:
        return [json.loads(line) for line in stream]


@pytest.mark.parametrize("vector", ["LM_seed1_first-valid", "HM_seed1_first-valid", "LM_seed2_random902",
                                    "HM_seed2_random902"])
def test_trace_reproduces_the_shared_vectors(tmp_path: Path, vector: str) -> None:
    shared = SHARED_VECTORS / f"{vector}.jsonl.gz"
    dataset, seed, policy = re.fullmatch(r"(LM|HM)_seed(\d+)_(.+)", vector).groups()  # type: ignore[union-attr]
    # the random traces were drawn with the original's private generator: replay their actions
    spec = policy if policy == "first-valid" else f"replay:{shared}"
    out = tmp_path / "t.jsonl.gz"
    result = run_script("trace", "--orders", dataset, "--seed", seed, "--policy", spec, "--out", out)
    assert "decisions, t_end" in result.stdout
    ours, theirs = read_lines(out), read_lines(shared)
    assert len(ours) == len(theirs)
    if spec.startswith("replay:"):
        assert ours[0].pop("policy") == spec
        theirs[0].pop("policy")
    for line, (a, b) in enumerate(zip(ours, theirs, strict=True), start=1):
        assert_json_close(a, b, f"{vector} line {line}")


def test_trace_replay_mismatch_names_the_decision(tmp_path: Path) -> None:
    shared = SHARED_VECTORS / "LM_seed2_random902.jsonl.gz"
    result = run_script("trace", "--orders", "LM", "--seed", "1", "--policy", f"replay:{shared}", "--out",
                        tmp_path / "t.jsonl.gz", expect_ok=False)
    assert result.returncode == 2
    assert re.search(r"decision k=\d+: (frame|mask|agent)", result.stderr), result.stderr
    assert not (tmp_path / "t.jsonl.gz").exists()


def test_evaluate_writes_results_equal_to_an_in_process_run(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    result = run_script("evaluate", "--orders", "HM", "--policy", "fr=F1,pc=random:4,pr1=R5,pr2=S2", "--episodes",
                        "6", "--seed", "3", "--json", out, "--jobs", "2")
    assert re.search(r"fr=F1,pc=random:4,pr1=R5,pr2=S2\s+6\s+\d+\.\d", result.stdout), result.stdout
    data = json.loads(out.read_text())
    assert data["orders"] == "HM"
    assert data["orders_id"] == load_orders("HM").id()
    assert data["policy"] == "fr=F1,pc=random:4,pr1=R5,pr2=S2"
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", data["code_revision"])
    assert data["command"].startswith("python -m aope_trainer.evaluation.evaluate --orders HM")
    assert [e["seed"] for e in data["episodes"]] == [3, 4, 5, 6, 7, 8]
    makespans = np.array([e["makespan_s"] for e in data["episodes"]])
    assert data["mean_s"] == pytest.approx(makespans.mean())
    assert data["std_s"] == pytest.approx(makespans.std())
    assert all(e["makespan_s"] == e["t_end"] / 10 for e in data["episodes"])
    assert all(e["decisions"]["PR1"] == e["decisions"]["PR2"] == 200 for e in data["episodes"])
    # two worker processes and the fast path change nothing: the Python-called path in this process agrees
    here = EpisodeRunner(load_orders("HM"), fast_path=False).run("fr=F1,pc=random:4,pr1=R5,pr2=S2", range(3, 9))
    assert [e["t_end"] for e in data["episodes"]] == [end.t_end for end in here]
    assert [e["decisions"] for e in data["episodes"]] == [end.decisions for end in here]


def test_evaluate_on_user_order_files(tmp_path: Path) -> None:
    generated = load_orders("generated:low-mix:11")
    (tmp_path / "orders.csv").write_text(generated.csv_text())
    (tmp_path / "places.csv").write_text(generated.locations_text())
    out = tmp_path / "eval.json"
    run_script("evaluate", "--orders", tmp_path / "orders.csv", "--locations", tmp_path / "places.csv", "--t-ofs",
               "5.5", "--policy", "first-valid", "--episodes", "2", "--seed", "1", "--json", out, "--jobs", "1")
    data = json.loads(out.read_text())
    assert data["orders_id"]["sha256"] == generated.sha256
    assert data["t_ofs"] == 5.5
    here = EpisodeRunner(generated, fast_path=False).run("first-valid", [1, 2])
    assert [e["t_end"] for e in data["episodes"]] == [end.t_end for end in here]


@pytest.mark.parametrize(("args", "message"), [
    (["--policy", "F3-P7-R9-S2"], "rule 'R9'"),
    (["--policy", "random", "--orders", "XX"], "XX"),
    (["--policy", "random", "--episodes", "0"], "--episodes must be >= 1, got 0"),
])
def test_evaluate_reports_bad_arguments(args: list[str], message: str) -> None:
    result = run_script("evaluate", *args, expect_ok=False)
    assert result.returncode == 2
    assert message in result.stderr


@pytest.mark.parametrize("orders_spec", ["LM", "HM", "generated:low-mix:5"])
def test_builtin_fast_path_equals_the_python_called_path(orders_spec: str) -> None:
    orders = load_orders(orders_spec)
    fast = EpisodeRunner(orders)
    if not fast.fast_path:
        pytest.skip("the built-in fast path needs the compiled core (AOPE_SIM_BACKEND=python is set)")
    python_called = EpisodeRunner(orders, fast_path=False)
    for spec in ["random:3", "first-valid", "last-valid", "F3-P7-R4-S2", "F6-P5-R2-S7",
                 "fr=F4,pc=random:1,pr1=R0,pr2=last-valid"]:
        seeds = [1, 2, 10001]
        assert fast.run(spec, seeds) == python_called.run(spec, seeds), spec


def sweep_args(out: Path, *extra: str) -> list[str | Path]:
    return ["--orders", "LM", "--json", out, "--rules", "F3,F1,P7,R4,S2,S1", "--screen-episodes", "2",
            "--final-episodes", "3", "--top", "2", "--jobs", "2", *extra]


def test_rule_sweep_ranks_resumes_and_refuses_other_options(tmp_path: Path) -> None:
    out = tmp_path / "sweep.json"
    result = run_script("rule_sweep", *sweep_args(out))
    data = json.loads(out.read_text())
    assert sorted(data["screening"]) == ["F1-P7-R4-S1", "F1-P7-R4-S2", "F3-P7-R4-S1", "F3-P7-R4-S2"]
    top = data["top"]
    assert len(top) == 2
    assert top[0]["mean_s"] <= top[1]["mean_s"]
    screened = sorted(data["screening"].values())
    assert sorted(entry["screen_mean_s"] for entry in top) == screened[:2]
    assert data["best"]["name"] == top[0]["name"]
    assert data["best_mean_s"] == top[0]["mean_s"]
    assert data["best"]["rules"] == dict(zip(["FR", "PC", "PR1", "PR2"], top[0]["name"].split("-"), strict=True))
    assert f"best {data['best']['name']}" in result.stdout
    # the best's figures are those of evaluating it on the final seeds
    ends = EpisodeRunner(load_orders("LM")).run(data["best"]["name"], [10001, 10002, 10003])
    assert data["best_mean_s"] == pytest.approx(np.mean([end.makespan_s for end in ends]))

    # a partial file (one screening result and the re-evaluation missing) is completed to the same result
    partial = {key: value for key, value in data.items() if key not in ("best", "best_mean_s", "best_std_s", "top")}
    partial["screening"] = {k: v for k, v in data["screening"].items() if k != "F1-P7-R4-S1"}
    partial["final"] = {}
    out.write_text(json.dumps(partial))
    run_script("rule_sweep", *sweep_args(out))
    resumed = json.loads(out.read_text())
    assert resumed["top"] == data["top"]
    assert resumed["screening"] == data["screening"]

    refused = run_script("rule_sweep", *sweep_args(out, "--screen-seed", "5"), expect_ok=False)
    assert refused.returncode == 2
    assert "field 'screen_seeds'" in refused.stderr


def test_bench_sim_writes_one_row_per_path(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    run_script("bench_sim", "--orders", "LM", "--episodes", "1", "--repeats", "1", "--json", out)
    rows = json.loads(out.read_text())
    paths = {(row["policy"], row["path"]) for row in rows}
    assert {("random:0", "python-called"), ("F3-P7-R4-S2", "python-called"), ("random-batched", "vectorised")} <= paths
    assert all(row["orders"] == "LM" and row["ms_per_episode"] > 0 and row["decisions_per_s"] > 0 for row in rows)


@dataclass(frozen=True, kw_only=True)
class ExampleConfig:
    name: str = option(help="required")
    count_ticks: int = option(3, help="an int")
    scale: float | None = option(None, help="optional float")
    quiet: bool = option(False, help="a flag")


def test_config_command_line_comes_from_the_dataclass() -> None:
    config = parse_config(ExampleConfig, ["--name", "x", "--count-ticks", "7", "--scale", "0.5", "--quiet"], "t", "")
    assert config == ExampleConfig(name="x", count_ticks=7, scale=0.5, quiet=True)
    assert parse_config(ExampleConfig, ["--name", "y"], "t", "") == ExampleConfig(name="y")
    with pytest.raises(SystemExit):
        parse_config(ExampleConfig, ["--count-ticks", "7"], "t", "")


def test_config_command_line_refuses_unsupported_field_types() -> None:
    @dataclass(frozen=True)
    class Unsupported:
        values: list[int] = field(default_factory=list)

    with pytest.raises(TypeError, match=r"Unsupported.values: command-line fields must be"):
        parse_config(Unsupported, [], "t", "")
