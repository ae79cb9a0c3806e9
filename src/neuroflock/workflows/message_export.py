"""ONNX export of a message-passing model (issue #41) as the per-agent functions one
robot runs, built node by node with :mod:`neuroflock.workflows.export`'s helpers.

A message model's agents exchange messages inside a control step, so one step is not
a function of one agent's features: it is four functions with a radio exchange
between them (:mod:`neuroflock.learning.numpy_message`, the NumPy reference). The
export is a folder of one ONNX graph per function, N (agents) symbolic in every one
(1 on a robot, n to run a flock at once):

===============  ==========================================  ===========================
file             inputs                                      outputs
===============  ==========================================  ===========================
encode.onnx      ``features (N, F)``, ``carry (N, W)``       ``h (N, hidden)``
send.onnx        ``h (N, hidden)``                           ``message (N, W)``
receive.onnx     ``h``, ``features``, ``messages (N, k, W)``  ``h_out (N, hidden)``
decode.onnx      ``h (N, hidden)``                           ``acceleration (N, d)``,
                                                             ``carry_out (N, W)``
===============  ==========================================  ===========================

``carry`` and ``carry_out`` exist only for a model with a carry. ``features`` are raw
(the graphs normalise them); ``messages`` row s is the message of the agent in the
s-th kNN slot (k <= tokens, symbolic; a slot out of view may hold anything);
``acceleration`` is denormalised and bounded in norm by amax. Per control step::

    h = encode(features, carry)
    repeat M times: broadcast send(h); h = receive(h, features, messages heard)
    acceleration, carry = decode(h)

Every graph's ``metadata_props`` hold ``function``, ``rounds`` (M), ``width`` (W),
``bytes_per_step`` (4 W M, what an agent sends per control step), ``message_dtype``,
``tokens``, ``hazard_tokens``, ``radius``, ``carry``, ``hidden``, ``scenario``,
``amax`` and ``loop`` (the lines above).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import ConfigError
from neuroflock.core.io import atomic_path
from neuroflock.learning.modelio import MESSAGE_ARCH, TrainedModel
from neuroflock.learning.numpy_message import MessagePolicy, flock_step
from neuroflock.workflows.export import (
    Graph,
    bounded_head,
    checked_amax,
    checked_proto,
    masked_pools,
    normalised,
    require_onnx,
    token_phi,
)

FUNCTIONS = ("encode", "send", "receive", "decode")
"""The per-agent graphs, in the order an agent runs them; file ``NAME.onnx`` each."""
LOOP = (
    "h = encode(features, carry); repeat rounds times: broadcast message = send(h), "
    "h = receive(h, features, messages of the agents in the kNN slots); "
    "acceleration, carry = decode(h)"
)


def _encode(g: Graph, model: TrainedModel) -> list[str]:
    """``encode``: the pools of phi (and psi) of the tokens, the context and the carry,
    through ``enc`` into ``h``. Returns the extra input names (the carry's)."""
    s = model.spec
    x = normalised(g, model)
    k, hz, t = s.tokens, s.hazard_tokens, s.token_size
    parts = _pools(g, s, g.cut(x, 0, k * t, 1), k, "phi")
    if hz:
        parts += _pools(g, s, g.cut(x, k * t, (k + hz) * t, 1), hz, "psi.0")
    parts.append(g.cut(x, (k + hz) * t, s.inputs, 1))
    if s.carry:
        parts.append("carry")
    g.node(g.act, [g.dense("enc", g.op("Concat", *parts, axis=-1))], ["h"])
    return ["carry"] if s.carry else []


def _pools(g: Graph, spec: Any, block: str, k: int, layer: str) -> list[str]:
    """One token group's pools as ``message.MessageNet`` makes them: mean, max and for
    ``geo`` ``mean * count / k``."""
    z, seen = token_phi(g, spec, block, k, layer)
    mean, top, count = masked_pools(g, z, seen)
    if spec.phi_inputs != "geo":
        return [mean, top]
    k_f = g.shared(f"tokens_{k}", np.array(float(k), np.float32))
    return [mean, top, g.op("Div", g.op("Mul", mean, count), k_f)]


def _receive(g: Graph, model: TrainedModel) -> None:
    """``receive``: one round's edge, masked pools and residual update into ``h_out``;
    the first k tokens (k read from the shape of ``messages``) meet the messages."""
    s = model.spec
    x = normalised(g, model)
    k = g.op("Shape", "messages", start=1, end=2)  # int64 [k]
    block = g.cut(x, 0, s.tokens * s.token_size, 1)
    z, seen = token_phi(g, s, block, s.tokens, "phi", first=k)
    e = g.op(g.act, g.dense("edge", g.op("Concat", "messages", z, axis=-1)))
    mean, top, _ = masked_pools(g, e, seen)
    step = g.op(g.act, g.dense("update", g.op("Concat", "h", mean, top, axis=-1)))
    g.node("Add", ["h", step], ["h_out"])


def _decode(g: Graph, model: TrainedModel, amax: float) -> None:
    """``decode``: rho and the bounded head into ``acceleration``; ``carry_out``."""
    y = "h"
    for i in range(model.spec.layers):
        y = g.op(g.act, g.dense(f"rho.{i}", y))
    bounded_head(g, model, y, amax)
    if model.spec.carry:
        g.node("Tanh", [g.dense("keep.0", "h")], ["carry_out"])


def _metadata(model: TrainedModel, function: str, amax: float) -> dict[str, Any]:
    s = model.spec
    return {
        "arch": MESSAGE_ARCH,
        "function": function,
        "rounds": s.rounds,
        "width": s.width,
        "bytes_per_step": s.bytes_per_step,
        "message_dtype": "float32",
        "tokens": s.tokens,
        "hazard_tokens": s.hazard_tokens,
        "radius": repr(model.radius),
        "carry": str(s.carry).lower(),
        "hidden": s.hidden,
        "encoding": model.encoding,
        "scenario": model.scenario,
        "amax": repr(amax),
        "inputs": "raw features (normalised inside the graph)",
        "loop": LOOP,
    }


def build_message_onnx(model: TrainedModel, amax: float | None = None) -> dict[str, Any]:
    """The four ``ModelProto`` of ``model``'s per-agent functions (see the module doc),
    by function name. ConfigError for another arch or an unsound model or bound."""
    amax = checked_amax(model, amax)
    if model.spec.arch != MESSAGE_ARCH:
        raise ConfigError(f"not a message-passing model: arch {model.spec.arch}")
    require_onnx()  # the clear error before the import below
    from onnx import TensorProto, helper

    s = model.spec
    f, h, w = s.inputs, s.hidden, s.width

    def value(name: str, *shape: Any) -> Any:
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", *shape])

    carry = [value("carry", w)] if s.carry else []
    carry_out = [value("carry_out", w)] if s.carry else []
    plans: dict[str, tuple[Callable[[Graph], Any], list[Any], list[Any]]] = {
        "encode": (lambda g: _encode(g, model), [value("features", f), *carry], [value("h", h)]),
        "send": (
            lambda g: g.node("Identity", [g.dense("send", "h")], ["message"]),
            [value("h", h)],
            [value("message", w)],
        ),
        "receive": (
            lambda g: _receive(g, model),
            [value("h", h), value("features", f), value("messages", "k", w)],
            [value("h_out", h)],
        ),
        "decode": (
            lambda g: _decode(g, model, amax),
            [value("h", h)],
            [value("acceleration", s.outputs), *carry_out],
        ),
    }
    out = {}
    for name, (build, inputs, outputs) in plans.items():
        g = Graph(model)
        build(g)
        meta = _metadata(model, name, amax)
        out[name] = checked_proto(g, f"neuroflock_message_{name}", inputs, outputs, meta)
    return out


def export_message_onnx(
    model: TrainedModel, folder: str | Path, amax: float | None = None
) -> list[Path]:
    """Write ``FOLDER/{encode,send,receive,decode}.onnx`` (each atomically; the folder
    created). Returns the four paths."""
    protos = build_message_onnx(model, amax)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, proto in protos.items():
        path = out / f"{name}.onnx"
        with atomic_path(path) as tmp:
            tmp.write_bytes(proto.SerializeToString())
        paths.append(path)
    return paths


class OnnxMessageAgent:
    """The exported graphs run with onnxruntime, with :class:`MessagePolicy`'s
    functions (so :func:`~neuroflock.learning.numpy_message.flock_step` drives them);
    an input without the agent axis (one agent's vectors) gets it added and removed."""

    def __init__(self, folder: str | Path):
        try:
            import onnxruntime as ort
        except ImportError:
            raise ConfigError(
                "running an ONNX export needs onnxruntime (neuroflock[onnx])"
            ) from None
        folder = Path(folder)
        self.sessions = {}
        for name in FUNCTIONS:
            path = folder / f"{name}.onnx"
            if not path.is_file():
                raise ConfigError(f"{str(folder)!r} holds no {name}.onnx (a message export)")
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1  # tiny graphs; one thread is the robot's case
            self.sessions[name] = ort.InferenceSession(
                str(path), opts, providers=["CPUExecutionProvider"]
            )
        meta = self.sessions["send"].get_modelmeta().custom_metadata_map
        self.metadata: dict[str, str] = dict(meta)
        self.rounds = int(meta["rounds"])
        self.width = int(meta["width"])
        self.carry = meta["carry"] == "true"

    def _run(self, name: str, one: bool, **feeds: Any) -> list[np.ndarray]:
        arrays = {k: np.asarray(v, np.float32) for k, v in feeds.items()}
        if one:
            arrays = {k: v[None] for k, v in arrays.items()}
        out = self.sessions[name].run(None, arrays)
        return [o[0] for o in out] if one else out

    def encode(self, features: np.ndarray, carry: np.ndarray | None = None) -> np.ndarray:
        one = np.ndim(features) == 1
        extra = {"carry": carry} if self.carry else {}
        return self._run("encode", one, features=features, **extra)[0]

    def send(self, h: np.ndarray) -> np.ndarray:
        return self._run("send", np.ndim(h) == 1, h=h)[0]

    def receive(self, h: np.ndarray, features: np.ndarray, messages: np.ndarray) -> np.ndarray:
        return self._run("receive", np.ndim(h) == 1, h=h, features=features, messages=messages)[0]

    def decode(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        out = self._run("decode", np.ndim(h) == 1, h=h)
        return out[0], (out[1] if self.carry else None)


def check_message_onnx(
    model: TrainedModel,
    folder: str | Path,
    amax: float | None = None,
    agents: int = 12,
    steps: int = 3,
    seed: int = 0,
) -> float:
    """Max |onnxruntime - NumPy reference| (accelerations and carry) over ``steps``
    control steps of one flock of random features (drawn from the input normaliser's
    distribution) and a random sensing graph (every agent's ``min(tokens, agents - 1)``
    distinct others), the carry fed back. Infinite when either side is not finite."""
    policy = MessagePolicy.from_trained(model)
    policy.amax = checked_amax(model, amax)
    agent = OnnxMessageAgent(folder)
    rng = np.random.default_rng(seed)
    k = min(model.spec.tokens, agents - 1)
    carries = [policy.init_carry(agents)] * 2
    worst = 0.0
    for _ in range(steps):
        x = model.x_norm.mean + model.x_norm.std * rng.normal(size=(agents, model.spec.inputs))
        idx = np.stack(
            [rng.permutation(np.delete(np.arange(agents), i))[:k] for i in range(agents)]
        )
        (a, ca), (b, cb) = (
            flock_step(p, x.astype(np.float32), idx, c)
            for p, c in zip((agent, policy), carries, strict=True)
        )
        pairs = [(a, b)] + ([(ca, cb)] if policy.carry else [])
        if not all(np.all(np.isfinite(u)) and np.all(np.isfinite(v)) for u, v in pairs):
            return math.inf
        worst = max(worst, *(float(np.max(np.abs(u - v))) for u, v in pairs))
        carries = [ca, cb]
    return worst
