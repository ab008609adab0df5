"""The default policy of an order set: the rule sweep's best combination where it was measured.

The table is what `scripts/rule_sweep.sh` found (aope_trainer/results/rule_sweep_<orders>.json, re-checked by
tests/test_policies.py); it is keyed by the order set's sha256, so a modified LM or HM file falls back to
DEFAULT_POLICY instead of inheriting a result measured on other data.
"""

from __future__ import annotations

from aope_sim_node.sim.orders import OrderSet

__all__ = ["BEST_RULES", "DEFAULT_POLICY", "default_policy"]

DEFAULT_POLICY = "F3-P7-R4-S2"
"""The best rule combination on LM: the default for order sets the rule sweep has not measured."""

BEST_RULES: dict[str, tuple[str, str]] = {
    "LM": ("78fbfa39cd4ca02df90d7bfc447bd3a74b1119a98b99a436731bc34a3a09f546", "F3-P7-R4-S2"),
    "HM": ("e751e782239f3dd8f5ac6a00eb9cf00afd1a0a5e22ecd577e2ce7020b112e3b1", "F1-P6-R5-S2"),
}
"""order-set name → (its sha256, the sweep's best combination on it)"""


def default_policy(orders: OrderSet) -> str:
    """The rule sweep's best combination for these orders, else DEFAULT_POLICY."""
    sha256, best = BEST_RULES.get(orders.name, ("", DEFAULT_POLICY))
    return best if sha256 == orders.sha256 else DEFAULT_POLICY
