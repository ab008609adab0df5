"""The benchmarks that compare: bench_pairs' medians per figure (rates inverted so that a ratio above 1 is a
slowdown either way), a failed run run once more (noted) and a second failure ending the sitting, and a bad --old
refused before any work starts; bench_parallel_runs' bad --runs refused before
any training."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from aope_trainer.bench.bench_pairs import Bench, run_once, compare

ROOT = Path(__file__).resolve().parents[1]


def test_medians_are_compared_and_a_rate_counts_as_slower_when_it_falls():
    def runs_of(pairs: list[tuple[float, float]]) -> list[dict[str, float]]:
        return [{"update_s": seconds, "read_transitions_per_s": rate} for seconds, rate in pairs]

    runs = {"old": runs_of([(1.0, 100.0), (9.0, 90.0), (1.2, 110.0)]),
            "new": runs_of([(1.3, 80.0), (1.1, 95.0), (1.25, 99.0)])}
    time_row, rate_row = compare(runs, tolerance_pct=5.0)
    assert (time_row["old_median"], time_row["new_median"]) == (1.2, 1.25)  # the outlier 9.0 does not count
    assert time_row["slowdown"] == pytest.approx(1.25 / 1.2) and time_row["within_tolerance"]
    assert rate_row["slowdown"] == pytest.approx(100 / 95) and rate_row["within_tolerance"] is False


def _flaky_checkout(tmp_path: Path, failures: int) -> tuple[Path, Bench]:
    """A checkout whose benchmark script fails its first `failures` runs, then writes its figure."""
    scripts = tmp_path / "checkout" / "scripts"
    scripts.mkdir(parents=True)
    (scripts / "setup.sh").write_text("")
    (scripts / "bench_flaky.sh").write_text(f"""
count=$(cat runs 2>/dev/null || echo 0); echo $((count + 1)) > runs
if [ "$count" -lt {failures} ]; then echo "run $count: no policy announcement" >&2; exit 1; fi
echo '{{"p50_ms": 0.5}}' > "$2"
""")
    return scripts.parent, Bench("bench_flaky.sh", (), lambda figures: {"p50_ms": figures["p50_ms"]})


def test_a_failed_run_runs_once_more_and_is_noted(tmp_path: Path):
    checkout, bench = _flaky_checkout(tmp_path, failures=1)
    retries: list = []
    assert run_once(checkout, bench, tmp_path / "out.json", retries) == {"p50_ms": 0.5}
    assert len(retries) == 1 and "no policy announcement" in retries[0]["failure"]


def test_a_second_failure_ends_the_sitting(tmp_path: Path):
    checkout, bench = _flaky_checkout(tmp_path, failures=2)
    with pytest.raises(RuntimeError, match="run 1: no policy announcement"):
        run_once(checkout, bench, tmp_path / "out.json", [])


def test_an_old_side_that_is_neither_a_checkout_nor_a_revision_is_refused():
    done = subprocess.run([sys.executable, "-m", "aope_trainer.bench.bench_pairs", "--old", "no-such-revision"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip() == ("bench_pairs: --old no-such-revision: neither a checkout directory (with "
                                   "scripts/setup.sh) nor a git revision")


@pytest.mark.parametrize(("runs", "message"), [
    ("illr:HM", "--runs must name two runs FRAMEWORK:ORDERS,FRAMEWORK:ORDERS, got 'illr:HM'"),
    ("illr:HM,ppo:LM", "--runs: unknown framework in ppo:LM (known: "),
])
def test_bench_parallel_runs_refuses_bad_runs_before_training(runs: str, message: str):
    done = subprocess.run([sys.executable, "-m", "aope_trainer.bench.bench_parallel_runs", "--runs", runs],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith(f"bench_parallel_runs: {message}"), done.stderr
