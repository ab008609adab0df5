"""critic_probe.sh on the committed ILLR LM run: FR's critic is a constant (every second-layer unit saturated), so
its explained variance is exactly 0, while PC's critic tracks its returns (README, explained-variance figure)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from aope_agents.policies.registry import resolve
from aope_sim_node.sim.orders import load_orders
from aope_trainer.data.collector import Collector, CollectorConfig

ROOT = Path(__file__).resolve().parents[1]
ILLR_LM = ROOT / "aope_trainer" / "results" / "training" / "illr-lm-s1"


def _probe(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(ROOT / "scripts" / "critic_probe.sh"), *args], capture_output=True, text=True,
                          timeout=300)


def test_the_illr_fr_critic_is_saturated_to_a_constant_and_pc_tracks_its_returns(tmp_path: Path) -> None:
    with Collector(CollectorConfig(orders="LM", lockstep=4)) as collector:
        collector.collect(resolve(f"ckpt:{ILLR_LM}@best", load_orders("LM")), [10001, 10002, 10003, 10004],
                          tmp_path / "bag")
    done = _probe("--checkpoint", f"{ILLR_LM}@best", "--bag", str(tmp_path / "bag"))
    assert done.returncode == 0, done.stderr
    lines = {line.split(":")[0].strip(): line for line in done.stdout.splitlines()[1:]}
    assert sorted(lines) == ["FR", "PC", "PR1", "PR2"]
    assert "values" in lines["FR"] and "± 0;" in lines["FR"]  # one value for every state
    assert "explained variance 0.0000;" in lines["FR"] and "100.0% of units constant" in lines["FR"]
    fr_returns = float(re.search(r"returns (\S+) ±", lines["FR"]).group(1))
    pc_returns = float(re.search(r"returns (\S+) ±", lines["PC"]).group(1))
    assert fr_returns < 30 * pc_returns < 0  # FR's local returns are ~100× the others'
    assert float(re.search(r"explained variance (\S+);", lines["PC"]).group(1)) > 0.9


def test_a_missing_checkpoint_is_one_line_and_exit_2(tmp_path: Path) -> None:
    done = _probe("--checkpoint", str(tmp_path / "nothing"), "--bag", str(tmp_path))
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert str(tmp_path / "nothing") in done.stderr
