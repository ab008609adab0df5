"""The policy-swap study (swap_study.sh): its configurations, Welch's statistics against the textbook formulas, bad
input refused before anything runs, and the live study on a serving ROS deployment giving the headless study
episode for episode."""

from __future__ import annotations

import json
import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from ros_support import ROOT, ros_environment

from aope_trainer.evaluation.swap_study import main, swap_specs, welch_comparison


def _study(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(ROOT / "scripts" / "swap_study.sh"), "--no-progress", *args], env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_configurations_swap_one_agent_at_a_time_then_all() -> None:
    assert swap_specs("cdsc", "illr") == [
        ("none", "cdsc"), ("FR", "default=cdsc,fr=illr"), ("PC", "default=cdsc,pc=illr"),
        ("PR1", "default=cdsc,pr1=illr"), ("PR2", "default=cdsc,pr2=illr"), ("all", "illr")]


def test_welch_statistics_are_the_textbook_ones() -> None:
    rng = np.random.default_rng(2)
    base, other = rng.normal(2850, 70, 192), rng.normal(2950, 110, 150)
    result = welch_comparison(base, other)
    va, vb = other.var(ddof=1) / len(other), base.var(ddof=1) / len(base)
    t = (other.mean() - base.mean()) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (len(other) - 1) + vb**2 / (len(base) - 1))
    assert result["welch_t"] == pytest.approx(t, rel=1e-12) and result["welch_df"] == pytest.approx(df, rel=1e-12)
    assert result["change_pct"] == pytest.approx(100 * (other.mean() / base.mean() - 1), rel=1e-12)
    low, high = result["change_pct_ci95"]
    assert low < result["change_pct"] < high and 0 < result["p_value"] < 1e-6
    assert welch_comparison(np.full(4, 3000.0), np.full(4, 3000.0))["p_value"] is None  # no variance: undefined


@pytest.mark.parametrize(("args", "message"), [
    (["--base", "fr=cdsc,default=random"], "--base must be one policy spec for every agent"),
    (["--swap", "pc=illr"], "--swap must be one policy spec for every agent"),
    (["--episodes", "1"], "--episodes must be >= 2"),
    (["--over", "dds"], "--over must be one of headless, ros"),
    # an order set with no bundled policy (the last --orders counts): LM's bundles grow as training goes on
    (["--orders", "generated:low-mix:3", "--base", "random", "--swap", "illr"],
     "no illr policy is bundled for the order set generated:low-mix:3"),
])
def test_bad_input_is_refused_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   args: list[str], message: str) -> None:
    assert main(["--orders", "LM", "--json", str(tmp_path / "out.json"), *args]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and "none " not in captured.out
    assert not (tmp_path / "out.json").exists()


@pytest.mark.ros
def test_the_live_swap_on_a_ros_deployment_gives_the_headless_study(tmp_path: Path) -> None:
    args = ["--orders", "LM", "--base", "cdsc", "--swap", "random", "--episodes", "2", "--seed", "10001"]
    headless = _study(*args, "--json", str(tmp_path / "headless.json"), "--plot", str(tmp_path / "swap.png"))
    assert headless.returncode == 0, headless.stderr
    with ros_environment(tmp_path) as env:
        ros = _study(*args, "--json", str(tmp_path / "ros.json"), "--over", "ros", "--ros-dir", str(tmp_path / "ros"),
                     env=env)
    assert ros.returncode == 0, ros.stderr
    results = {name: json.loads((tmp_path / f"{name}.json").read_text()) for name in ("headless", "ros")}
    rows = {name: result["rows"] for name, result in results.items()}
    assert [row["agent"] for row in rows["ros"]] == ["none", "FR", "PC", "PR1", "PR2", "all"]
    assert [row["makespans_s"] for row in rows["ros"]] == [row["makespans_s"] for row in rows["headless"]]
    assert rows["ros"][2]["policies"]["PC"]["policy_id"] == "random:0"
    assert rows["ros"][2]["policies"]["FR"]["policy_id"].startswith("cdsc:LM@")
    assert all(row["change_pct"] > 0 for row in rows["ros"][1:])  # random is worse than CDSC everywhere
    assert (tmp_path / "swap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # one deployment, whose agent nodes took each configuration live (their policy changed without a restart)
    (logs,) = (tmp_path / "ros").glob("*/logs")
    for agent, swapped_in in (("fr", 1), ("pc", 2), ("pr1", 3), ("pr2", 4)):
        changes = re.findall(r"policy '([^']+)' answers from k \d+ \(change (\d+)\)", (logs / f"{agent}.log").read_text())
        expected = ["random:0" if row in (swapped_in, 5) else "cdsc" for row in range(1, 6)]
        assert [policy.split(":")[0] if policy.startswith("cdsc") else policy for policy, _ in changes] == expected
        assert [int(change) for _, change in changes] == [1, 2, 3, 4, 5]
