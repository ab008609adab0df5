"""Actors as ONNX files, for deployment where there is no Python stack (ONNX Runtime in C++, a PLC gateway, …).

    scripts/export_policy.sh cdsc --orders LM --format onnx --out DIR      DIR/FR.onnx, PC.onnx, PR1.onnx, PR2.onnx
    onnx:DIR[:greedy]                                                       the registry's kind that runs them

One file per agent, written with onnx.helper (no torch): the §16.1 actor and the §16.2 masked distribution,

    inputs   actor_input float32 [N, n_in]       obs ++ mask ++ [frame/5e4], as the trainer's actor reads it
             mask        float32 [N, n_actions]  1 = legal, 0 = not
    outputs  probabilities float32 [N, n_actions]  π̂ = q / Σq with q = softmax(logits) ⊙ mask
             logits        float32 [N, n_actions]
    graph    Gemm → Tanh → Gemm → Tanh → Gemm → Softmax → Mul → ReduceSum → Div   (opset 17)

and metadata_props: policy_id (the source's, e.g. cdsc:LM@1a2b3c4d), agent, framework, orders and orders_sha256
(the order set it was trained on), input_dim, hidden and n_actions.

An `onnx:` policy acts like its source: greedy takes the first valid action of largest logit (= argmax q), sampling
draws u from the counter generator keyed by (episode seed, agent, k) on the learned policies' stream and takes the
first valid action whose cumulative π̂ (renormalised in float64) exceeds u. ONNX Runtime's float32 arithmetic is
not the core's bit for bit (probabilities agree within 1e-6), so its id is the source's with an `onnx:` prefix
(`onnx:cdsc:LM@1a2b3c4d`): the weights are named, but results are not claimed to be the same bits. Files made
for other order data are refused before anything runs. onnx is imported only to export and onnxruntime only
when an `onnx:` spec is resolved, so that other launches start no slower.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aope_agents.learned.checkpoint import Checkpoint, CheckpointDims, CheckpointError, actor_keys, weights_sha256
from aope_agents.learned.mlp import SAMPLING_STREAM, as_float32
from aope_agents.learned.policy import GREEDY_SUFFIX, LearnedPolicy, learned_policy_id, needs_orders, split_greedy
from aope_agents.policies.errors import PolicySpecError
from aope_agents.policies.policy import Policy, PolicySource
from aope_interfaces_py.agents import AGENT_NAMES, AgentId
from aope_sim_node.sim.counter_rng import counter_hash_batch
from aope_sim_node.sim.orders import OrderSet

__all__ = ["ONNX_KIND", "OPSET", "OnnxActor", "actor_model", "export_onnx", "onnx_file_name", "onnx_policy_kind"]

ONNX_KIND = "onnx"
OPSET = 17
"""Opset and IR version 8 of the files: read by every ONNX Runtime since 1.12."""
_IR_VERSION = 8
INPUT, MASK, PROBABILITIES, LOGITS = "actor_input", "mask", "probabilities", "logits"
_SIZES = ("input_dim", "hidden", "n_actions")


def onnx_file_name(name: str) -> str:
    return f"{name}.onnx"


def actor_model(layers: list[tuple[np.ndarray, np.ndarray]], metadata: dict[str, str]) -> Any:
    """The onnx.ModelProto of a three-layer tanh actor (weights [out, in], biases [out]) and its §16.2 outputs."""
    import onnx  # deferred: only exporting needs it
    from onnx import TensorProto, helper, numpy_helper

    (w0, _), _, (w4, _) = layers
    n_in, n_actions = w0.shape[1], w4.shape[0]
    initializers, nodes, previous = [], [], INPUT
    for index, (weight, bias) in enumerate(layers):
        names = (f"layer{index}.weight", f"layer{index}.bias")
        initializers += [numpy_helper.from_array(as_float32(array), name) for array, name in zip((weight, bias), names)]
        last = index == len(layers) - 1
        linear = LOGITS if last else f"layer{index}.linear"
        nodes.append(helper.make_node("Gemm", [previous, *names], [linear], transB=1))
        if not last:
            previous = f"layer{index}.tanh"
            nodes.append(helper.make_node("Tanh", [linear], [previous]))
    initializers.append(numpy_helper.from_array(np.array([-1], np.int64), "last_axis"))
    nodes += [
        helper.make_node("Softmax", [LOGITS], ["p"], axis=-1),
        helper.make_node("Mul", ["p", MASK], ["q"]),
        helper.make_node("ReduceSum", ["q", "last_axis"], ["q_total"], keepdims=1),
        helper.make_node("Div", ["q", "q_total"], [PROBABILITIES]),
    ]

    def tensor(name: str, width: int) -> Any:
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", width])

    graph = helper.make_graph(nodes, "aope_actor", [tensor(INPUT, n_in), tensor(MASK, n_actions)],
                              [tensor(PROBABILITIES, n_actions), tensor(LOGITS, n_actions)], initializers)
    model = helper.make_model(graph, producer_name="aope", opset_imports=[helper.make_opsetid("", OPSET)],
                              ir_version=_IR_VERSION)
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)
    return model


def export_onnx(checkpoint: Checkpoint, out: str | Path) -> list[Path]:
    """Write DIR/<AGENT>.onnx for each agent of the checkpoint; returns the files written."""
    import onnx  # deferred: only exporting needs it

    out = Path(out)
    files = [out / onnx_file_name(name) for name in AGENT_NAMES]
    taken = [file.name for file in files if file.exists()]
    if taken:
        raise CheckpointError(f"{out}: {', '.join(taken)} already exist (export into a new directory)")
    meta = checkpoint.meta
    models = []
    for agent, name in enumerate(AGENT_NAMES):
        actor = checkpoint.actors[name]
        weights = [actor[key] for key in actor_keys()]
        layers = list(zip(weights[0::2], weights[1::2]))
        metadata = {"policy_id": learned_policy_id(meta.framework, meta.orders, weights_sha256(actor), False),
                    "agent": name, "framework": meta.framework, "orders": meta.orders,
                    "orders_sha256": meta.orders_sha256, "input_dim": str(meta.dims.actor_input[agent]),
                    "hidden": str(meta.hidden), "n_actions": str(meta.dims.n_actions[agent])}
        models.append(actor_model(layers, metadata))
    out.mkdir(parents=True, exist_ok=True)
    for model, file in zip(models, files, strict=True):
        onnx.save_model(model, file)
    return files


@dataclass(frozen=True)
class _FileMeta:
    policy_id: str
    agent: str
    orders: str
    orders_sha256: str
    input_dim: int
    n_actions: int


def _file_meta(path: Path, props: dict[str, str]) -> _FileMeta:
    fields = ("policy_id", "agent", "orders", "orders_sha256", *_SIZES)
    missing = [key for key in fields if key not in props]
    if missing:
        raise CheckpointError(f"{path}: metadata_props lack {missing} (has {sorted(props)}); export it with"
                              f" scripts/export_policy.sh --format onnx")
    try:
        sizes = {key: int(props[key]) for key in ("input_dim", "n_actions")}
    except ValueError:
        raise CheckpointError(f"{path}: metadata_props input_dim and n_actions must be integers, got"
                              f" {props['input_dim']!r} and {props['n_actions']!r}") from None
    return _FileMeta(props["policy_id"], props["agent"], props["orders"], props["orders_sha256"], **sizes)


class OnnxActor:
    """One agent's actor file run by ONNX Runtime, with MaskedActor's act() (so LearnedPolicy drives it)."""

    def __init__(self, path: Path) -> None:
        import onnxruntime  # deferred: only onnx: policies need it

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1  # rows are few; the cores are shared
        options.log_severity_level = 3
        try:
            self._session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own types for a missing, damaged or foreign file
            raise CheckpointError(f"{path}: not an ONNX model ONNX Runtime can run ({type(error).__name__}:"
                                  f" {error})") from None
        self.path = path
        self.meta = _file_meta(path, dict(self._session.get_modelmeta().custom_metadata_map))

    def run(self, x: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(probabilities, logits), float32 [rows, n_actions]."""
        probabilities, logits = self._session.run(
            [PROBABILITIES, LOGITS], {INPUT: np.asarray(x, np.float32), MASK: np.asarray(masks, np.float32)})
        return probabilities, logits

    def act(self, x: np.ndarray, masks: np.ndarray, seeds: np.ndarray, agent: int, ks: np.ndarray,
            greedy: bool) -> tuple[np.ndarray, np.ndarray]:
        """As MaskedActor.act: (actions int64 [rows], log π̂(a) float64 [rows]; 0 when greedy)."""
        valid = np.asarray(masks) != 0
        empty = np.flatnonzero(~valid.any(axis=1))
        if empty.size:
            row = int(empty[0])
            raise ValueError(f"no valid action in batch row {row} (k={int(ks[row])}): the mask is all zeros")
        probabilities, logits = self.run(x, valid)
        rows = np.arange(valid.shape[0])
        if greedy:
            return np.argmax(np.where(valid, logits, -np.inf), axis=1).astype(np.int64), np.zeros(rows.size)
        pi = np.where(valid, probabilities.astype(np.float64), 0.0)
        total = pi.sum(axis=1)
        bad = np.flatnonzero(~(total > 0.0))
        if bad.size:
            row = int(bad[0])
            raise ValueError(f"batch row {row} (k={int(ks[row])}): every valid action has probability 0")
        pi /= total[:, None]
        u = (counter_hash_batch(seeds, agent, ks, SAMPLING_STREAM) >> np.uint64(11)) * (1.0 / (1 << 53))
        past = valid & (u[:, None] < np.cumsum(pi, axis=1))
        last_valid = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
        actions = np.where(past.any(axis=1), np.argmax(past, axis=1), last_valid)
        return actions.astype(np.int64), np.log(pi[rows, actions])


def _check_fits(actor: OnnxActor, name: str, agent: int, orders: OrderSet) -> None:
    meta, dims = actor.meta, CheckpointDims.of(orders)
    if meta.agent != name:
        raise CheckpointError(f"{actor.path}: the actor of {meta.agent}, not of {name}")
    if meta.orders_sha256 != orders.sha256:
        raise CheckpointError(f"{actor.path} was made for the order set {meta.orders} (sha256"
                              f" {meta.orders_sha256[:12]}…), but the order set in use is {orders.name} (sha256"
                              f" {orders.sha256[:12]}…)")
    if (meta.input_dim, meta.n_actions) != (dims.actor_input[agent], dims.n_actions[agent]):
        raise CheckpointError(f"{actor.path}: the actor maps {meta.input_dim} inputs to {meta.n_actions} actions, but"
                              f" {name} on the order set {orders.name} has {dims.actor_input[agent]} inputs and"
                              f" {dims.n_actions[agent]} actions")


def onnx_policy_kind(argument: str | None, orders: OrderSet | None) -> Any:
    """The registry's builder of onnx:DIR[:greedy]: every agent's file is opened and checked against the order set
    before anything runs."""
    if not argument:
        raise PolicySpecError("onnx needs the directory of exported files: onnx:DIR[:greedy] (DIR/FR.onnx …)")
    text, greedy = split_greedy(argument)
    directory, orders = Path(text), needs_orders(ONNX_KIND, orders)
    missing = [onnx_file_name(name) for name in AGENT_NAMES if not (directory / onnx_file_name(name)).is_file()]
    if missing:
        raise CheckpointError(f"onnx:{directory}: {', '.join(missing)} not found (write them with"
                              f" scripts/export_policy.sh SPEC --orders {orders.name} --format onnx --out {directory})")
    actors = {}
    for agent, name in enumerate(AGENT_NAMES):
        actors[name] = OnnxActor(directory / onnx_file_name(name))
        _check_fits(actors[name], name, agent, orders)
    source = PolicySource(spec=f"{ONNX_KIND}:{argument}", path=str(directory))

    def make(agent: AgentId) -> Policy:
        actor = actors[AGENT_NAMES[agent]]
        policy_id = f"{ONNX_KIND}:{actor.meta.policy_id}" + (GREEDY_SUFFIX if greedy else "")
        return LearnedPolicy(agent, actor, policy_id, greedy, source)  # type: ignore[arg-type]

    return make
