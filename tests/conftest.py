"""Shared fixtures: the authors' order sets, the reference traces and small episode drivers."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from aope_sim_node.sim.counter_rng import choose_valid
from aope_sim_node.sim.orders import OrderSet, load_orders

SHARED = Path(__file__).resolve().parents[2] / "shared"
VECTORS = SHARED / "vectors"
TRACE_FILES = sorted(VECTORS.glob("*.jsonl.gz"))
TEST_DATA = Path(__file__).resolve().parent / "data"
SPEC_END_TICKS = json.loads((TEST_DATA / "spec_end_ticks.json").read_text())
"""§19.2 as data: "index_policies" (orders, policy, seeds, t_end, decisions) and "rules" (orders, policy, seed, t_end)"""
INDEX_POLICY_ROWS = SPEC_END_TICKS["index_policies"]
RULE_ROWS = [(row["orders"], row["policy"], row["seed"], row["t_end"]) for row in SPEC_END_TICKS["rules"]]


def read_trace(path: Path) -> tuple[dict, list[dict], dict]:
    """(header, decision lines, end line) of a trace in the vectors format."""
    with gzip.open(path, "rt") as stream:
        lines = [json.loads(line) for line in stream if line.strip()]
    return lines[0], lines[1:-1], lines[-1]


@pytest.fixture(scope="session")
def lm() -> OrderSet:
    return load_orders("LM")


@pytest.fixture(scope="session")
def hm() -> OrderSet:
    return load_orders("HM")


def random_action(mask: np.ndarray, seed: int, agent: int, k: int) -> int:
    """A policy-free uniform choice among the valid actions (counter-based, reproducible)."""
    return choose_valid(mask, seed, agent, k, stream=7)[0]
