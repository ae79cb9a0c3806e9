"""The DNC networks: the paper's parameter counts, the Keras LSTM cell, normalisers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.learning import models
from neuroflock.learning.modelio import ModelSpec, Normalizer, param_count


def _module_count(spec: ModelSpec) -> int:
    """Parameters of the actual flax module (not the formula); shapes only, no init work."""
    from flax import nnx

    abstract = nnx.eval_shape(lambda: models.build(spec))
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(abstract, nnx.Param)))


def test_dnn_has_the_papers_18370_parameters_with_24_features():
    spec = models.paper_spec("dnn", 24, 2)
    assert (spec.hidden, spec.layers, spec.activation) == (64, 5, "sigmoid")
    assert param_count(spec) == _module_count(spec) == 18_370


def test_3d_dnn_has_the_papers_31923_parameters():
    spec = models.paper_spec("dnn", 36, 3)
    assert (spec.hidden, spec.layers, spec.activation) == (84, 5, "relu")
    assert param_count(spec) == _module_count(spec) == 31_923


@pytest.mark.parametrize("inputs", [1, 24, 28, 36, 38])
def test_dnn_count_is_64_inputs_plus_16834(inputs):
    spec = models.paper_spec("dnn", inputs, 2)
    assert param_count(spec) == _module_count(spec) == 64 * inputs + 16_834


def test_the_papers_other_counts_do_not_fit_its_feature_sizes():
    # Documented in neuroflock.learning.models: 19,138 fits 36 inputs (not 38),
    # 19,266 fits 38 (not 28); a Keras 2 x 34 LSTM with 24 inputs has 17,478, and no
    # input size gives the paper's 18,644.
    def dnn(f):
        return param_count(models.paper_spec("dnn", f, 2))

    assert dnn(36) == 19_138 and dnn(38) == 19_266
    assert dnn(38) != 19_138 and dnn(28) != 19_266
    lstm = {f: param_count(models.paper_spec("lstm", f, 2)) for f in range(1, 200)}
    assert lstm[24] == _module_count(models.paper_spec("lstm", 24, 2)) == 17_478
    assert 18_644 not in lstm.values()


def test_module_tensors_match_the_declared_layout():
    for spec in (models.paper_spec("dnn", 24, 2), models.paper_spec("lstm", 28, 2)):
        tensors = models.to_tensors(models.init_params(spec, seed=3))
        assert {k: v.shape for k, v in tensors.items()} == spec.tensor_shapes()
        back = models.to_tensors(models.from_tensors(spec, tensors))
        assert all(np.array_equal(back[k], tensors[k]) for k in tensors)


def test_lstm_cell_is_keras_with_sigmoid_activation():
    """One step equals the Keras equations with sigmoid in place of tanh (gates i, f, g, o)."""
    spec = models.paper_spec("lstm", 5, 2, hidden=4, layers=1, window=3)
    params = models.init_params(spec, seed=1)
    t = models.to_tensors(params)
    rng = np.random.default_rng(0)
    x, h, c = (rng.normal(size=s).astype(np.float32) for s in ((7, 5), (7, 1, 4), (7, 1, 4)))
    step = jax.jit(lambda p, *a: models.lstm_step(spec, p, *a))
    y, h1, c1 = step(params, jnp.asarray(x), jnp.asarray(h), jnp.asarray(c))

    def sig(v):
        return 1.0 / (1.0 + np.exp(-v))

    z = x @ t["cells.0.kernel"] + h[:, 0] @ t["cells.0.recurrent_kernel"] + t["cells.0.bias"]
    i, f, g, o = np.split(z, 4, axis=-1)
    c_ref = sig(f) * c[:, 0] + sig(i) * sig(g)
    h_ref = sig(o) * sig(c_ref)
    np.testing.assert_allclose(np.asarray(c1)[:, 0], c_ref, atol=1e-6)
    np.testing.assert_allclose(np.asarray(h1)[:, 0], h_ref, atol=1e-6)
    np.testing.assert_allclose(np.asarray(y), h_ref @ t["head.kernel"] + t["head.bias"], atol=1e-6)
    # Keras's unit forget bias: the forget gate's bias block starts at one.
    assert np.all(t["cells.0.bias"][4:8] == 1.0) and np.all(t["cells.0.bias"][:4] == 0.0)


def test_lstm_window_forward_equals_stepping():
    spec = models.paper_spec("lstm", 6, 2, hidden=8, window=5)
    params = models.init_params(spec, seed=2)
    xs = jax.random.normal(jax.random.key(0), (3, 4, 5, 6))  # (..., W, F)
    ys = jax.jit(lambda p, x: models.apply_lstm(spec, p, x))(params, xs)
    step = jax.jit(lambda p, *a: models.lstm_step(spec, p, *a))
    h = c = jnp.zeros((3, 4, spec.layers, spec.hidden))
    for k in range(5):
        y, h, c = step(params, xs[..., k, :], h, c)
        np.testing.assert_allclose(np.asarray(ys[..., k, :]), np.asarray(y), atol=1e-6)


def test_normalizer_floors_constant_features_and_inverts():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(4, 50, 6, 5)).astype(np.float32)
    x[..., 0] = 0.0  # the relative encoding's self-position slot
    norm = Normalizer.fit(x, floor=1e-3)
    assert norm.std[0] == np.float32(1e-3) and norm.mean[0] == 0.0
    z = (x - norm.mean) / norm.std
    assert np.all(np.isfinite(z))
    np.testing.assert_allclose(z[..., 1:].reshape(-1, 4).mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z[..., 1:].reshape(-1, 4).std(0), 1.0, atol=1e-4)
    back = Normalizer.from_json(norm.to_json(), 5)
    assert np.array_equal(back.mean, norm.mean) and np.array_equal(back.std, norm.std)


def test_spec_rejects_unknown_arch_and_activation():
    with pytest.raises(ValueError, match="arch"):
        ModelSpec("cnn", 24, 2, 64, 5, "sigmoid")
    with pytest.raises(ValueError, match="activation"):
        ModelSpec("dnn", 24, 2, 64, 5, "gelu")
