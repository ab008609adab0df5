"""The compiled core's public face: the one module that imports the private extension `aope_sim_node.sim._core`
(C++ sources in aope_sim_node/src/, built by scripts/setup.sh; its types and docs in _core.pyi). Every other
module, in any package, takes the core's parts from here.

Without a built core, AVAILABLE is False and asking for a part raises ImportError saying how to build it; the
simulator then falls back to the pure-Python reference (aope_sim_node.sim.simulator.backend_name).
"""

from __future__ import annotations

from typing import Any

try:
    from aope_sim_node.sim import _core
except ImportError:
    _core = None

__all__ = ["AVAILABLE", "DecisionStamper", "MlpActor", "Sim", "VecSim", "check_builtin_policy",
           "fill_float64_payloads", "fill_message_headers", "run_episodes"]

AVAILABLE = _core is not None and hasattr(_core, "Sim")
"""The compiled core is built (and not a stale one without the simulator)."""

if AVAILABLE:
    Sim = _core.Sim
    VecSim = _core.VecSim
    run_episodes = _core.run_episodes
    check_builtin_policy = _core.check_builtin_policy
    MlpActor = _core.MlpActor
    DecisionStamper = _core.DecisionStamper
    fill_float64_payloads = _core.fill_float64_payloads
    fill_message_headers = _core.fill_message_headers


def __getattr__(name: str) -> Any:
    if name in __all__:
        raise ImportError(f"the compiled core aope_sim_node.sim._core is not built (asked for {name}): run "
                          "scripts/setup.sh")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
