"""The decision path's fast paths agree with the general ones: decoding with the validating construction (same
message or same error), encoding with the general writer (same bytes), RulePolicy.act with choose_lexicographic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from aope_agents.policies.policy import PolicyRequest
from aope_agents.policies.rules import RulePolicy, choose_lexicographic, rule_keys
from aope_interfaces_py.agents import OBS_DIMS, RULE_FEATURE_DIMS, AgentId
from aope_interfaces_py.codec import (
    ActionMsg,
    DecisionAppliedMsg,
    DecisionRequestMsg,
    decode_serialized,
    encode_serialized,
    layout_of,
    values_of,
)

SPECIALS = [0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 3.0, 4.0, -2.0, 2.0**53, 2.0**53 + 2, -(2.0**53), -(2.0**53) - 2, 1e300,
            float("nan"), float("inf"), float("-inf")]


def _request(agent: AgentId, n_actions: int, features: bool) -> DecisionRequestMsg:
    rng = np.random.default_rng(int(agent))
    mask = (rng.random(n_actions) < 0.5).astype(np.int8)
    mask[0] = 1
    return DecisionRequestMsg(
        run=5, episode=1, seed=9, k=17, agent=agent, conveyor=1 if agent == AgentId.PC else -1, frame=300,
        attempt=0, observation=rng.random(OBS_DIMS[agent]), mask=mask,
        rule_features=rng.integers(0, 9, (n_actions, RULE_FEATURE_DIMS[agent])).astype(float) if features else None)


def _outcome(make: object) -> tuple:
    try:
        message = make()  # type: ignore[operator]
    except Exception as error:  # noqa: BLE001 - the type and text are what is compared
        return ("error", type(error).__name__, str(error))
    out: list[object] = [type(message).__name__]
    for spec in dataclasses.fields(message):
        value = getattr(message, spec.name)
        name = spec.name
        if isinstance(value, np.ndarray):
            out.append((name, value.dtype.str, value.shape, value.tobytes()))
        else:
            out.append((name, type(value).__name__, repr(value)))
    return tuple(out)


def _validated(cls: type, message: object, data: np.ndarray) -> object:
    """What decoding must give: the validating construction from the wire values (arrays as slices)."""
    values = {}
    dims = layout_of(message)  # type: ignore[arg-type]
    fields = {label.partition("=")[0]: (label, size, stride) for label, size, stride in dims}
    for name in (spec.name for spec in dataclasses.fields(cls)):
        if name not in fields:
            values[name] = None
            continue
        label, size, stride = fields[name]
        if "=" in label:
            values[name] = label.partition("=")[2]
        elif name in ("observation", "mask", "rule_features", "global_state"):
            values[name] = data[stride : stride + size]
        else:
            values[name] = float(data[stride])
    return cls(**values)


@pytest.mark.parametrize("message", [
    _request(AgentId.FR, 42, True), _request(AgentId.PC, 16, True), _request(AgentId.PR1, 3, True),
    _request(AgentId.PR2, 4, False), ActionMsg(run=3, episode=0, seed=-4, k=8, agent=AgentId.PR1, action=2,
                                               log_prob=-0.5, policy="R4")])
def test_fast_decoding_gives_what_validation_gives(message: DecisionRequestMsg | ActionMsg) -> None:
    cls = type(message)
    payload = encode_serialized(message)
    values = values_of(message)
    prefix = payload[: len(payload) - 8 * values.size]
    scalars = 12 if cls is DecisionRequestMsg else values.size
    for index in range(1, values.size):  # data[0], the wire version, is checked first of all (test_codec)
        for special in SPECIALS if index < scalars or index % 7 == 0 else SPECIALS[:6]:
            data = values.copy()
            data[index] = special
            tampered = prefix + data.tobytes()
            expected = _outcome(lambda: _validated(cls, message, data))  # noqa: B023
            if expected[0] == "error" and "finite" in expected[2]:
                continue  # finiteness is checked on the whole vector first, with its own message (test_codec)
            for _ in range(2):  # a new layout, then a known one
                assert _outcome(lambda: decode_serialized(tampered, cls)) == expected, (index, special)  # noqa: B023


def test_fast_encoding_is_byte_identical() -> None:
    request = _request(AgentId.PC, 16, True)
    variants = [
        request,
        DecisionRequestMsg.trusted(**{**request.__dict__, "rule_features": None}),
        DecisionRequestMsg.trusted(**{**request.__dict__, "mask": request.mask.astype(bool), "seed": np.int64(3)}),
        DecisionRequestMsg.trusted(**{**request.__dict__, "observation": request.observation.astype(np.float32)}),
        ActionMsg.trusted(run=1, episode=2, seed=3, k=4, agent=AgentId.FR, action=np.int64(5),
                          log_prob=np.float32(-0.7), policy="random:2"),
        DecisionAppliedMsg.trusted(run=1, episode=2, seed=3, k=4, agent=AgentId.PC, conveyor=2, frame=9,
                                   applied_frame=12, action=1, log_prob=0.0, global_state=np.linspace(0, 1, 242),
                                   policy="P7"),
    ]
    for message in variants:
        general = layout_of(message), values_of(message)
        payload = encode_serialized(message)
        assert payload.endswith(general[1].tobytes())
        decoded = decode_serialized(payload)
        assert layout_of(decoded) == general[0] and np.array_equal(values_of(decoded), general[1])


@pytest.mark.parametrize("agent", list(AgentId))
def test_rule_act_equals_choose_lexicographic(agent: AgentId) -> None:
    rng = np.random.default_rng(10 + int(agent))
    columns = RULE_FEATURE_DIMS[agent]
    for trial in range(3000):
        rule = trial % 8
        n_actions = int(rng.choice([1, 3, 4, 16, 42]))
        features = rng.integers(-3, 4, (n_actions, columns)).astype(float)
        if trial % 10 == 0:
            features[rng.integers(n_actions), rng.integers(columns)] = rng.choice([np.nan, np.inf, -np.inf])
        mask = (rng.random(n_actions) < rng.random()).astype(np.int8)
        reference = int(choose_lexicographic(mask[None, :], features[None], rule_keys(agent, rule))[0])
        request = PolicyRequest(seed=1, k=trial, agent=agent, conveyor=-1, frame=0, mask=mask, rule_features=features)
        if reference < 0:
            with pytest.raises(ValueError, match=f"no valid action at k={trial}"):
                RulePolicy(agent, rule).act(request)
        else:
            assert RulePolicy(agent, rule).act(request) == (reference, 0.0)
