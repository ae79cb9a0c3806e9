"""A message-passing model on one robot (issue #41): the NumPy per-agent reference
(``numpy_message``) and its ONNX graphs (``message_export``) equal the JAX step, with
M = 0 and M = 2, with and without a carry, with the predator's token; the bytes per
step of the model card; bad files refused in one line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import require
from model_files import edited_copy, hidden9, run_without_jax
from neuroflock.commands.cli import main
from neuroflock.controllers.message import make_message, message_params, to_model
from neuroflock.core.config import PlantConfig, RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.learning import message
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import GEO_EPS, META_FILE, load_model, save_model
from neuroflock.learning.numpy_infer import NumpyPolicy, Surroundings, encode_tokens
from neuroflock.learning.numpy_message import (
    GEO_EPS as NP_GEO_EPS,
)
from neuroflock.learning.numpy_message import (
    MessagePolicy,
    flock_step,
    message_shapes,
    sensing_graph,
)
from neuroflock.learning.tokens import hazard_tokens
from neuroflock.scenarios import get_scenario, initial_state

K = 6
RADIUS = 4.0
AGENTS = 12
STEPS = 3
TOL = 1e-5
"""Float32 round-off: accelerations to TOL * amax, the carry (in [-1, 1]) to TOL."""
CASES = {
    "m0": ("basic", {"rounds": 0}),
    "m2": ("basic", {"rounds": 2}),
    "m2-carry": ("basic", {"rounds": 2, "carry": True}),
    "predator-m2-carry": ("predator", {"rounds": 2, "carry": True, "phi_inputs": "pv"}),
}


ONE = pytest.mark.parametrize("case", ["m2-carry"], indirect=True)
"""A test that needs one model: the carried M = 2 one (the same module fixture)."""


def _spec(scenario: str, **kw) -> message.MessageSpec:
    scen = get_scenario(scenario)
    f = feature_size(scen, K, "tokens")
    base = dict(hidden=8, layers=1, width=4, hazard_tokens=hazard_tokens(scen))
    return message.MessageSpec(f, scen.dim, K, **(base | kw))


def _states(scenario: str) -> list:
    """STEPS states of two flocks (different draws, so the carry meets new views)."""
    cfg = RunConfig(scenario=ScenarioConfig(name=scenario, agents=AGENTS), runs=2)
    return [initial_state(dataclasses.replace(cfg, seed=4 + i)) for i in range(STEPS)]


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def case(request, tmp_path_factory):
    """A random-init model saved as a folder, amax at the median of its unbounded
    accelerations (so that about half the rows are bounded), the JAX step jitted, and
    the JAX accelerations and carries of STEPS steps (carry fed back)."""
    scenario, kw = CASES[request.param]
    spec = _spec(scenario, **kw)
    scen = get_scenario(scenario)
    rng = np.random.default_rng(0)
    f, d = spec.inputs, spec.outputs
    x_norm = (rng.normal(size=f) * 0.1, 1.0 + rng.random(f))
    y_norm = (rng.normal(size=d) * 0.1, 1.0 + rng.random(d))
    params = message_params(message.init_params(spec, 3), x_norm, y_norm)
    states = _states(scenario)
    probe = make_message(spec, scen, RADIUS, 1e6)
    raw = MessagePolicy.from_trained(to_model(probe, params, PlantConfig(amax=1e6)))
    carry0 = raw.init_carry(AGENTS)
    if spec.carry:
        carry0 = rng.uniform(-0.9, 0.9, carry0.shape).astype(np.float32)
    norms = []
    for flock in range(2):
        c = carry0
        for state in states:
            feats, idx = probe.graph(state)
            acc_raw, c = flock_step(raw, np.asarray(feats[flock]), np.asarray(idx[flock]), c)
            norms.append(np.linalg.norm(acc_raw, axis=-1))
    amax = float(np.median(norms))
    ctrl = make_message(spec, scen, RADIUS, amax)
    folder = tmp_path_factory.mktemp(request.param) / "model"
    save_model(folder, to_model(ctrl, params, PlantConfig(amax=amax)))
    step = jax.jit(ctrl.step)
    carry = jnp.asarray(np.stack([carry0] * 2)) if spec.carry else ()
    steps = []
    for state in states:
        acc, new = step(params, state, carry)
        feats, idx = ctrl.graph(state)
        steps.append((*(np.asarray(a) for a in (feats, idx, acc)), carry, new))
        carry = new
    return {"name": request.param, "ctrl": ctrl, "folder": folder, "steps": steps, "amax": amax}


def _fly(agent, steps, per_agent: bool = False) -> float:
    """Max error of ``agent``'s flock steps against the JAX steps: accelerations in
    units of amax, and the carry; the agent's own carry fed back."""
    worst = 0.0
    for flock in range(2):
        carry = None
        for i, (feats, idx, acc, jax_carry, jax_new) in enumerate(steps):
            if i == 0 and agent.carry:
                carry = np.asarray(jax_carry)[flock]  # the same random start
            got, carry = flock_step(agent, feats[flock], idx[flock], carry, per_agent)
            worst = max(worst, float(np.max(np.abs(got - acc[flock]))) / agent_amax(agent))
            if agent.carry:
                worst = max(worst, float(np.max(np.abs(carry - np.asarray(jax_new)[flock]))))
            else:
                assert carry is None
    return worst


def agent_amax(agent) -> float:
    return float(agent.amax) if hasattr(agent, "amax") else float(agent.metadata["amax"])


def test_numpy_flock_step_equals_the_jax_step(case):
    """The per-agent functions, run for the whole flock at once and once per agent
    (each robot on its own vectors), give the JAX step's accelerations and carry."""
    policy = MessagePolicy.load(case["folder"])
    assert policy.amax == case["amax"] and policy.rounds == case["ctrl"].spec.rounds
    assert _fly(policy, case["steps"]) < TOL
    assert _fly(policy, case["steps"], per_agent=True) < TOL
    norms = np.linalg.norm(np.concatenate([s[2] for s in case["steps"]]), axis=-1)
    bounded = np.isclose(norms, case["amax"], rtol=1e-5)
    assert 0.2 < np.mean(bounded) < 0.9  # both bounded and free rows are compared
    assert np.all(norms <= case["amax"] * (1 + 1e-6))


@pytest.mark.parametrize("scenario", ["basic", "predator"])
def test_numpy_sensing_equals_the_jax_tokens_and_graph(scenario):
    """What a robot senses (NumPy encode_tokens, the predator's token included) and its
    kNN slots are the JAX controller's features and idx."""
    spec = _spec(scenario)
    ctrl = make_message(spec, get_scenario(scenario), RADIUS, 1.0)
    state = _states(scenario)[0]
    feats, idx = ctrl.graph(state)
    for b in range(2):
        pos, vel = np.asarray(state.pos[b]), np.asarray(state.vel[b])
        world = None
        if scenario == "predator":
            pp, pv = np.asarray(state.pred_pos[b, 0]), np.asarray(state.pred_vel[b, 0])
            world = Surroundings(pred_pos=pp, pred_vel=pv)
        got = encode_tokens(pos, vel, tokens=K, radius=RADIUS, world=world)
        np.testing.assert_allclose(got, np.asarray(feats[b]), rtol=0, atol=1e-5)
        assert np.array_equal(sensing_graph(pos, K), np.asarray(idx[b]))


def test_onnx_equals_numpy_and_jax(case, tmp_path):
    """The four exported graphs, run by onnxruntime for the flock and per agent, equal
    the JAX step and the NumPy reference; the metadata state the exchange."""
    require("onnxruntime")
    from neuroflock.workflows.message_export import (
        FUNCTIONS,
        OnnxMessageAgent,
        check_message_onnx,
        export_message_onnx,
    )

    model = load_model(case["folder"])
    paths = export_message_onnx(model, tmp_path / "onnx")
    assert [p.name for p in paths] == [f"{f}.onnx" for f in FUNCTIONS]
    agent = OnnxMessageAgent(tmp_path / "onnx")
    assert _fly(agent, case["steps"]) < TOL
    assert _fly(agent, case["steps"], per_agent=True) < TOL
    assert check_message_onnx(model, tmp_path / "onnx") < TOL
    s = model.spec
    for name, sess in agent.sessions.items():
        meta = sess.get_modelmeta().custom_metadata_map
        assert meta["function"] == name
        assert (int(meta["rounds"]), int(meta["width"])) == (s.rounds, s.width)
        assert int(meta["bytes_per_step"]) == 4 * s.width * s.rounds
        assert float(meta["radius"]) == RADIUS and int(meta["tokens"]) == K
        assert int(meta["hazard_tokens"]) == s.hazard_tokens


def test_the_model_card_states_the_bytes_per_step(case):
    """``model.json`` ``messages.bytes_per_step`` is 4 W M, and M times the bytes of
    what one agent's send() returns."""
    folder, spec = case["folder"], case["ctrl"].spec
    card = json.loads((folder / META_FILE).read_text())["messages"]
    policy = MessagePolicy.load(folder)
    feats = case["steps"][0][0][0, 0]  # agent 0 of flock 0
    sent = policy.send(policy.encode(feats, policy.init_carry()))
    assert sent.shape == (spec.width,) and sent.dtype == np.float32
    assert card == {
        "rounds": spec.rounds,
        "width": spec.width,
        "dtype": "float32",
        "bytes_per_step": 4 * spec.width * spec.rounds,
    }
    assert card["bytes_per_step"] == sent.nbytes * spec.rounds == policy.bytes_per_step


@ONE
def test_the_standalone_reference_needs_neither_jax_nor_neuroflock(case):
    """numpy_message.py beside numpy_infer.py runs with JAX and neuroflock unimportable."""
    src = Path(__file__).parents[1] / "src" / "neuroflock" / "learning"
    feats, idx, acc, carry, _ = case["steps"][0]
    out = run_without_jax(
        f"""
        import sys, numpy as np
        sys.path.insert(0, {str(src)!r})
        import numpy_message
        agent = numpy_message.MessagePolicy.load({str(case["folder"])!r})
        feats = np.array({feats[0].tolist()!r}, np.float32)
        carry = np.array({np.asarray(carry)[0].tolist()!r}, np.float32)
        acc, _ = numpy_message.flock_step(agent, feats, np.array({idx[0].tolist()!r}), carry)
        print(repr(acc.tolist()))
        """
    )
    np.testing.assert_allclose(np.array(eval(out)), acc[0], rtol=0, atol=TOL * case["amax"])


def test_the_file_readers_agree_with_the_package():
    """The standalone reader's shapes and geo softening are the package's."""
    assert float(NP_GEO_EPS) == np.float32(GEO_EPS)
    for scenario, kw in CASES.values():
        spec = _spec(scenario, **kw)
        arch = {"arch": "message", **dataclasses.asdict(spec)}
        assert message_shapes(arch) == spec.tensor_shapes()


@pytest.mark.parametrize(
    "change,numpy_says,package_says",
    [
        (
            lambda d: d["messages"].update(bytes_per_step=64),
            "messages.bytes_per_step is 64, the architecture sends 32",
            "messages.bytes_per_step is 64, the architecture's is 32",
        ),
        (
            hidden9,
            "tensors do not fit the architecture: edge.bias, edge.kernel",
            "does not fit its architecture",
        ),
        (
            lambda d: d["architecture"].update(activation="tanh"),
            "relu",
            "architecture.activation",
        ),
        (
            lambda d: d.update(weights_sha256="0" * 64),
            "does not match model.json",
            "does not match model.json",
        ),
    ],
)
@ONE
def test_a_bad_model_file_is_refused_in_one_line(case, tmp_path, change, numpy_says, package_says):
    bad = edited_copy(case["folder"], tmp_path / "bad", change)
    with pytest.raises(FileFormatError) as err:
        MessagePolicy.load(bad)
    assert numpy_says in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(FileFormatError) as err:
        load_model(bad)
    assert package_says in str(err.value)


@ONE
def test_the_wrong_reader_or_wrong_inputs_say_so(case, tmp_path):
    from neuroflock.workflows.export import export_onnx
    from neuroflock.workflows.message_export import OnnxMessageAgent, export_message_onnx

    folder = case["folder"]
    with pytest.raises(FileFormatError, match=r"load it with numpy_message\.MessagePolicy"):
        NumpyPolicy.load(folder)
    set_like = edited_copy(folder, tmp_path / "set", lambda d: d["architecture"].update(arch="set"))
    with pytest.raises(FileFormatError, match="'set' is not a message-passing model"):
        MessagePolicy.load(set_like)
    with pytest.raises(ConfigError, match="exports as per-agent graphs"):
        export_onnx(load_model(folder), tmp_path / "m.onnx")
    policy = MessagePolicy.load(folder)
    feats = case["steps"][0][0][0]
    with pytest.raises(ValueError, match="features of 32 values, the model takes 33"):
        policy.encode(feats[:, :-1], policy.init_carry(AGENTS))
    with pytest.raises(ValueError, match="carries a state of 4 values"):
        policy.encode(feats, None)
    h = policy.encode(feats, policy.init_carry(AGENTS))
    with pytest.raises(ValueError, match=r"messages \(\.\.\., k <= 6, 4\)"):
        policy.receive(h, feats, np.zeros((AGENTS, 7, 4), np.float32))
    with pytest.raises(ValueError, match="idx must be"):
        flock_step(policy, feats, np.zeros((AGENTS + 1, 3), int), policy.init_carry(AGENTS))
    if require("onnxruntime"):
        export_message_onnx(load_model(folder), tmp_path / "onnx")
        (tmp_path / "onnx" / "receive.onnx").unlink()
        with pytest.raises(ConfigError, match=r"holds no receive\.onnx"):
            OnnxMessageAgent(tmp_path / "onnx")


@ONE
def test_cli_export_writes_the_per_agent_graphs(case, tmp_path, capsys):
    """``neuroflock export MODEL --onnx FOLDER``: the four graphs, checked, the bytes
    per step in the summary; a file in the way is a one-line error."""
    require("onnxruntime")
    out = tmp_path / "onnx"
    assert main(["export", str(case["folder"]), "--onnx", str(out)]) == 0
    said = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == [
        "decode.onnx",
        "encode.onnx",
        "receive.onnx",
        "send.onnx",
    ]
    assert "2 rounds of 4 float32, 32 bytes an agent sends per control step" in said
    assert "onnxruntime matches the NumPy reference" in said
    (tmp_path / "file").write_text("x")
    assert main(["export", str(case["folder"]), "--onnx", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
