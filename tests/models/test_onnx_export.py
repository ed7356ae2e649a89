"""ONNX export: a valid graph that evaluates like the numpy reference."""

import dataclasses

import numpy as np
import onnx
import pytest
from onnx.reference import ReferenceEvaluator

from almpc.models.factory import random_continuous_mlp, random_discrete_mlp
from almpc.models.onnx_export import export_onnx


def evaluate_onnx(path, x, u):
    try:
        import onnxruntime

        session = onnxruntime.InferenceSession(str(path))
        return session.run(None, {"x": x, "u": u})[0]
    except ImportError:
        return ReferenceEvaluator(str(path)).run(None, {"x": x, "u": u})[0]


def states(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x = np.concatenate([rng.normal(size=(n, 6)), q, rng.normal(size=(n, 3))], axis=1)
    return x, rng.uniform(0.2, 1.0, (n, 4))


@pytest.mark.parametrize("frame", ["world", "heading"])
@pytest.mark.parametrize("position_update", ["euler", "trapezoid"])
@pytest.mark.parametrize("residual", [True, False])
def test_discrete_onnx_matches_numpy(tmp_path, residual, position_update, frame):
    rng = np.random.default_rng(0)
    model = random_discrete_mlp(rng, (64, 32, 32), dt=0.02, residual=residual)
    model = dataclasses.replace(model, position_update=position_update, frame=frame)
    path = export_onnx(model, tmp_path / "m.onnx")
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    x, u = states(rng, 25)  # the batch of the UT's sigma points; the batch axis is dynamic
    np.testing.assert_allclose(evaluate_onnx(path, x, u), model.step(x, u), atol=1e-10)
    x1, u1 = states(rng, 3)
    np.testing.assert_allclose(evaluate_onnx(path, x1, u1), model.step(x1, u1), atol=1e-10)


def test_continuous_onnx_matches_numpy(tmp_path):
    rng = np.random.default_rng(1)
    model = random_continuous_mlp(rng, (16, 16), dt=0.02)
    path = export_onnx(model, tmp_path / "c.onnx")
    onnx.checker.check_model(onnx.load(str(path)))
    x, u = states(rng, 10)
    np.testing.assert_allclose(evaluate_onnx(path, x, u), model.step(x, u), atol=1e-10)


def test_float32_export(tmp_path):
    rng = np.random.default_rng(2)
    model = random_discrete_mlp(rng, (16, 16))
    path = export_onnx(model, tmp_path / "f.onnx", dtype="float32")
    x, u = states(rng, 5)
    got = evaluate_onnx(path, x.astype(np.float32), u.astype(np.float32))
    np.testing.assert_allclose(got, model.step(x, u), atol=1e-5)
    with pytest.raises(ValueError, match="dtype"):
        export_onnx(model, tmp_path / "g.onnx", dtype="float16")
