"""ONNX export of one DNC control step, built node by node with ``onnx.helper``.

The graph is the controller of one flock's agents for one control step:

- inputs: ``features`` ``(N, F)`` float32, the raw per-agent features in the layout
  and encoding of the model (``model.json`` ``features``; the graph normalises them
  with the stored input normaliser; a set model's are its flat tokens and context);
  LSTM also ``h``, ``c`` ``(N, layers, hidden)``;
- outputs: ``acceleration`` ``(N, d)``, denormalised and bounded in norm by amax;
  LSTM also ``h_out``, ``c_out``.

N (agents) is a symbolic dimension. Every operation mirrors the JAX controller one to
one (same matmul order, same bound: rows with ``|y|^2 > amax^2`` are rescaled), so
onnxruntime reproduces it to float32 round-off; :func:`check_onnx` measures that.
The graph's ``metadata_props`` carry the encoding, neighbours (a set model's token
cap; its radius too), scenario and amax. A message-passing model's agents exchange
messages inside a step: it exports as four per-agent graphs instead
(:mod:`neuroflock.workflows.message_export`, built with this module's helpers).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import ConfigError
from neuroflock.core.io import atomic_path
from neuroflock.learning.modelio import (
    GEO_EPS,
    MAX_MAGNITUDE,
    MESSAGE_ARCH,
    TrainedModel,
    check_model,
)
from neuroflock.learning.numpy_infer import NumpyPolicy

OPSET = 17
_ACT_OP = {"sigmoid": "Sigmoid", "relu": "Relu", "tanh": "Tanh"}


def require_onnx() -> Any:
    try:
        import onnx
    except ImportError:
        raise ConfigError(
            "ONNX export needs the onnx extra: pip install 'neuroflock[onnx]'"
        ) from None
    return onnx


def checked_amax(model: TrainedModel, amax: float | None = None) -> float:
    """The acceleration bound to bake into an export: ``amax`` or the model's own.

    ConfigError unless ``model`` passes :func:`~neuroflock.learning.modelio.check_model`
    (the schema of ``model.json`` and finite tensors: an in-memory model may have
    been edited after loading) and the bound is a finite number > 0. A NaN or
    negative bound would otherwise be exported silently, and :func:`check_onnx` would
    find it "equal" to a NumPy reference that has the same bound.
    """
    try:
        check_model(model)
    except ValueError as exc:
        raise ConfigError(f"cannot export the model: {exc}") from None
    value = model.amax if amax is None else amax
    ok = isinstance(value, int | float | np.floating) and not isinstance(value, bool)
    # The graph squares amax in float32: keep amax^2 finite there too.
    if not (ok and math.isfinite(value) and 0 < value <= MAX_MAGNITUDE):
        src = "plant.amax of the model" if amax is None else "--amax"
        raise ConfigError(
            f"cannot export the model: {src} must be a finite number in (0, {MAX_MAGNITUDE:g}]"
            f", got {value!r}"
        )
    return float(value)


class Graph:
    """The nodes and initializers of one graph being built, with ``model``'s tensors.

    Every node's output is named ``KIND_I`` (I counts the nodes made), so a graph's
    names follow the order the nodes are made in.
    """

    def __init__(self, model: TrainedModel) -> None:
        from onnx import helper, numpy_helper

        self.helper, self.numpy_helper = helper, numpy_helper
        self.tensors = model.tensors
        self.act = _ACT_OP[model.spec.activation]
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self.count = 0
        self.shared_names: dict[str, str] = {}

    def const(self, name: str, value: np.ndarray) -> str:
        """An initializer ``name`` holding ``value``."""
        self.inits.append(self.numpy_helper.from_array(np.asarray(value), name))
        return name

    def shared(self, name: str, value: np.ndarray) -> str:
        """The initializer ``name``, made on first use only (the set network's)."""
        if name not in self.shared_names:
            self.shared_names[name] = self.const(name, value)
        return self.shared_names[name]

    def node(self, kind: str, inputs: list[str], outputs: list[str], **attrs: Any) -> None:
        """A node with named outputs."""
        self.nodes.append(self.helper.make_node(kind, inputs, outputs, **attrs))

    def op(self, kind: str, *inputs: str, **attrs: Any) -> str:
        """A node of one output; returns the output's name."""
        self.count += 1
        out = f"{kind.lower()}_{self.count}"
        self.node(kind, list(inputs), [out], **attrs)
        return out

    def dense(self, prefix: str, x: str) -> str:
        """``x @ kernel + bias`` of the model's layer ``prefix``."""
        k = self.const(f"{prefix}.kernel", self.tensors[f"{prefix}.kernel"])
        b = self.const(f"{prefix}.bias", self.tensors[f"{prefix}.bias"])
        return self.op("Add", self.op("MatMul", x, k), b)

    def cut(self, v: str, lo: int, hi: int, axis: int) -> str:
        """``v[lo:hi]`` along ``axis``."""
        return self.op(
            "Slice",
            v,
            self.shared(f"lo_{axis}_{lo}", np.array([lo], np.int64)),
            self.shared(f"hi_{axis}_{hi}", np.array([hi], np.int64)),
            self.shared(f"axis_{axis}", np.array([axis], np.int64)),
        )


def _set_graph(g: Graph, spec: Any, x: str) -> str:
    """The set network's nodes (``models.SetNet``) on normalised features ``x (N, F)``."""
    k, t = spec.tokens, spec.token_size
    hz = spec.hazard_tokens
    ctx = g.cut(x, (k + hz) * t, spec.inputs, 1)
    pools = _group(g, spec, g.cut(x, 0, k * t, 1), k, "phi.0")
    if hz:
        block = g.cut(x, k * t, (k + hz) * t, 1)
        pools += _group(g, spec, block, hz, "psi.0")
    y = g.op("Concat", *pools, ctx, axis=-1)
    for i in range(spec.layers):
        y = g.op(g.act, g.dense(f"rho.{i}", y))
    return y


def _group(g: Graph, spec: Any, block: str, k: int, layer: str) -> list[str]:
    """The pools of one token group (``models.SetNet``): ``block (N, k t)`` -> mean, max
    (and for ``geo`` the sum / k) of ``layer`` over the tokens in view, each ``(N, h)``."""
    z, seen = token_phi(g, spec, block, k, layer)
    mean, top, count = masked_pools(g, z, seen)
    pools = [mean, top]
    if spec.phi_inputs == "geo":  # the sum / k
        k_f = g.shared(f"tokens_{k}", np.array(float(k), np.float32))
        pools.append(g.op("Div", g.op("Mul", mean, count), k_f))
    return pools


def token_phi(
    g: Graph, spec: Any, block: str, k: int, layer: str, first: str | None = None
) -> tuple[str, str]:
    """``layer`` (phi or psi, then the activation) of the ``k`` tokens of ``block (N, k t)``:
    ``(N, k, h)`` and their in-view gate ``(N, k, 1)`` (bool). ``first``: an int64
    ``[j]`` tensor, keep only the first j tokens (a shape read at run time)."""
    t, f32 = spec.token_size, np.float32
    op, const = g.op, g.shared
    tok = op("Reshape", block, const(f"token_shape_{k}", np.array([-1, k, t], np.int64)))
    if first is not None:
        tok = op(
            "Slice",
            tok,
            const("lo_1_0", np.array([0], np.int64)),
            first,
            const("axis_1", np.array([1], np.int64)),
        )
    seen = op("Greater", g.cut(tok, 0, 1, 2), const("half", np.array(0.5, f32)))
    z = g.cut(tok, 1, t, 2)
    if spec.phi_inputs == "geo":  # models.geo_inputs
        d = spec.outputs
        p, v = g.cut(z, 0, d, 2), g.cut(z, d, 2 * d, 2)
        last = const("token_value_axis", np.array([2], np.int64))
        r2 = op(
            "Add",
            op("ReduceSum", op("Mul", p, p), last, keepdims=1),
            const("geo_eps", np.array(GEO_EPS, f32)),
        )
        r = op("Sqrt", r2)
        radial = op("Div", op("ReduceSum", op("Mul", p, v), last, keepdims=1), r)
        z = op("Concat", p, v, r, op("Div", p, r2), radial, axis=-1)
    return op(g.act, g.dense(layer, z)), seen


def masked_pools(g: Graph, z: str, seen: str) -> tuple[str, str, str]:
    """Masked mean and max over axis 1 of ``z (N, k, h)`` by ``seen (N, k, 1)`` (both 0
    when none is seen), and the count in view ``(N, 1)``."""
    f32 = np.float32
    op, const = g.op, g.shared
    zero = const("zero", np.array(0.0, f32))
    axis = const("token_axis", np.array([1], np.int64))
    count = op("ReduceSum", op("Cast", seen, to=1), axis, keepdims=0)  # (N, 1); to=FLOAT
    mean = op(
        "Div",
        op("ReduceSum", op("Where", seen, z, zero), axis, keepdims=0),
        op("Max", count, const("one_count", np.array(1.0, f32))),
    )
    top = op(
        "ReduceMax",
        op("Where", seen, z, const("minus_inf", np.array(-np.inf, f32))),
        axes=[1],
        keepdims=0,
    )
    return mean, op("Where", op("Greater", count, zero), top, zero), count


def _lstm_graph(g: Graph, spec: Any, x: str) -> str:
    """The LSTM's cells on normalised features ``x (N, F)`` from the carry ``h``, ``c``
    ``(N, layers, hidden)``; the new carry is ``h_out``, ``c_out``. Returns the last
    layer's output."""
    op, const = g.op, g.const
    split = const("gate_split", np.full(4, spec.hidden, np.int64))
    axis1 = const("axis1", np.array([1], np.int64))
    hs, cs = [], []
    for i in range(spec.layers):
        p = f"cells.{i}"
        idx = const(f"layer{i}", np.array(i, np.int64))
        h_i = op("Gather", "h", idx, axis=1)
        c_i = op("Gather", "c", idx, axis=1)
        z = op(
            "Add",
            op(
                "Add",
                op("MatMul", x, const(f"{p}.kernel", g.tensors[f"{p}.kernel"])),
                op(
                    "MatMul",
                    h_i,
                    const(f"{p}.recurrent_kernel", g.tensors[f"{p}.recurrent_kernel"]),
                ),
            ),
            const(f"{p}.bias", g.tensors[f"{p}.bias"]),
        )
        gates = [f"{p}.gate_{gate}" for gate in "ifgo"]
        g.node("Split", [z, split], gates, axis=-1)
        gi, gf, gg, go = gates
        c_new = op(
            "Add",
            op("Mul", op("Sigmoid", gf), c_i),
            op("Mul", op("Sigmoid", gi), op(g.act, gg)),
        )
        x = op("Mul", op("Sigmoid", go), op(g.act, c_new))
        hs.append(op("Unsqueeze", x, axis1))
        cs.append(op("Unsqueeze", c_new, axis1))
    g.node("Concat", hs, ["h_out"], axis=1)
    g.node("Concat", cs, ["c_out"], axis=1)
    return x


def bounded_head(g: Graph, model: TrainedModel, x: str, amax: float) -> None:
    """The head, denormalised, bounded in norm by ``amax`` into ``acceleration``."""
    f32 = np.float32
    y = g.op(
        "Add",
        g.op("Mul", g.dense("head", x), g.const("y_std", model.y_norm.std.astype(f32))),
        g.const("y_mean", model.y_norm.mean.astype(f32)),
    )
    # bound_norm: rows with |y|^2 > amax^2 rescaled to length amax, others unchanged.
    last = g.const("last_axis", np.array([-1], np.int64))
    sq = g.op("ReduceSum", g.op("Mul", y, y), last, keepdims=1)
    over = g.op("Greater", sq, g.const("amax_sq", np.array(amax * amax, f32)))
    norm = g.op("Sqrt", g.op("Where", over, sq, g.const("one", np.array(1.0, f32))))
    scaled = g.op("Mul", y, g.op("Div", g.const("amax", np.array(amax, f32)), norm))
    g.node("Where", [over, scaled, y], ["acceleration"])


def normalised(g: Graph, model: TrainedModel, features: str = "features") -> str:
    """The input ``features (N, F)`` normalised by the model's stored input normaliser."""
    f32 = np.float32
    return g.op(
        "Div",
        g.op("Sub", features, g.const("x_mean", model.x_norm.mean.astype(f32))),
        g.const("x_std", model.x_norm.std.astype(f32)),
    )


def checked_proto(
    g: Graph, name: str, inputs: list[Any], outputs: list[Any], meta: dict[str, Any]
) -> Any:
    """The checked ONNX ``ModelProto`` of graph ``g`` (opset :data:`OPSET`, IR version 8:
    readable by onnxruntime releases of the last years), ``meta`` in its
    ``metadata_props`` (values as strings)."""
    onnx = require_onnx()
    from onnx import helper

    graph = helper.make_graph(g.nodes, name, inputs, outputs, g.inits)
    proto = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="neuroflock"
    )
    proto.ir_version = 8
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, str(v)
    onnx.checker.check_model(proto)
    return proto


def build_onnx(model: TrainedModel, amax: float | None = None) -> Any:
    """The ONNX ``ModelProto`` of one control step of ``model`` (see the module doc).

    ``amax`` overrides the model's bound; ConfigError for an unsound model or bound
    (:func:`checked_amax`).
    """
    amax = checked_amax(model, amax)
    if model.spec.arch == MESSAGE_ARCH:
        # Its agents exchange messages: one step is not a function of one agent's features.
        raise ConfigError(
            "a message-passing model (arch message) exports as per-agent graphs: "
            "workflows.message_export.export_message_onnx, or neuroflock export MODEL "
            "--onnx FOLDER"
        )
    require_onnx()  # the clear error before the import below
    from onnx import TensorProto, helper

    spec = model.spec
    g = Graph(model)
    x = normalised(g, model)

    def value(name: str, shape: list[Any]) -> Any:
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)

    inputs = [value("features", ["N", spec.inputs])]
    outputs = [value("acceleration", ["N", spec.outputs])]
    if spec.arch == "dnn":
        for i in range(spec.layers):
            x = g.op(g.act, g.dense(f"hidden.{i}", x))
    elif spec.arch == "set":
        x = _set_graph(g, spec, x)
    else:
        x = _lstm_graph(g, spec, x)
        carry = ["N", spec.layers, spec.hidden]
        inputs += [value(s, carry) for s in ("h", "c")]
        outputs += [value(s, carry) for s in ("h_out", "c_out")]
    bounded_head(g, model, x, amax)
    meta = {
        "arch": spec.arch,
        "encoding": model.encoding,
        "neighbors": str(model.neighbors),
        **({"radius": repr(model.radius)} if spec.arch == "set" else {}),
        "scenario": model.scenario,
        "amax": repr(amax),
        "inputs": "raw features (normalised inside the graph)",
    }
    return checked_proto(g, f"neuroflock_dnc_{spec.arch}", inputs, outputs, meta)


def export_onnx(model: TrainedModel, path: str | Path, amax: float | None = None) -> Path:
    """Write the ONNX graph of ``model`` to ``path`` (atomically)."""

    proto = build_onnx(model, amax)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(proto.SerializeToString())
    return path


def run_onnx(path: str | Path, features: np.ndarray, carry: tuple = ()) -> tuple:
    """Run an exported step with onnxruntime: ``(acceleration, *carry)`` as NumPy."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ConfigError("checking an ONNX file needs onnxruntime (neuroflock[onnx])") from None
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {"features": np.asarray(features, np.float32)}
    if carry:
        feeds["h"], feeds["c"] = (np.asarray(a, np.float32) for a in carry)
    return tuple(sess.run(None, feeds))


def check_onnx(
    model: TrainedModel,
    path: str | Path,
    amax: float | None = None,
    agents: int = 64,
    steps: int = 3,
    seed: int = 0,
) -> float:
    """Max |onnxruntime - NumPy reference| over ``steps`` control steps of random features.

    The features are drawn from the input normaliser's distribution (mean + std * N(0, 1))
    and, for the LSTM, the carry is fed back. Infinite when either side gives a
    non-finite value (NaN equals nothing: it must fail the check, not pass it).
    """

    policy = NumpyPolicy.from_trained(model)
    policy.amax = checked_amax(model, amax)
    rng = np.random.default_rng(seed)
    ref_carry = policy.init_carry(agents)
    onnx_carry = ref_carry
    worst = 0.0
    for _ in range(steps):
        x = model.x_norm.mean + model.x_norm.std * rng.normal(size=(agents, model.spec.inputs))
        x = x.astype(np.float32)
        acc, ref_carry = policy.step(x, ref_carry)
        out = run_onnx(path, x, onnx_carry)
        onnx_carry = tuple(out[1:])
        pairs = [(out[0], acc), *zip(onnx_carry, ref_carry, strict=True)]
        if not all(np.all(np.isfinite(a)) and np.all(np.isfinite(b)) for a, b in pairs):
            return math.inf
        worst = max(worst, *(float(np.max(np.abs(a - b))) for a, b in pairs))
    return worst
