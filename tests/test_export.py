"""Tests of sb3_stream.export: ONNX / TorchScript files of the deterministic policy, normalization included."""

from __future__ import annotations

import copy
import subprocess
import sys
import textwrap
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import nn

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from sb3_stream import StreamAC, StreamQ, StreamTD  # noqa: E402
from sb3_stream.export import deterministic_policy_module, export  # noqa: E402

N_TRAIN_STEPS = 3000
N_OBS = 1000
ATOL = 1e-5


def _minatar_q() -> Any:
    pytest.importorskip("minatar")
    from sb3_stream.envs import make_env

    return StreamQ("CnnPolicy", make_env("MinAtar/Breakout-v1"), backend="auto", seed=0)


#: the trained models of the equivalence tests (built on first use, shared by the tests of this module)
BUILDERS: dict[str, Callable[[], Any]] = {
    "ac_gaussian_pendulum": lambda: StreamAC("MlpPolicy", "Pendulum-v1", backend="auto", seed=0),
    "ac_softmax_cartpole": lambda: StreamAC("MlpPolicy", "CartPole-v1", backend="auto", seed=0),
    "q_mlp_cartpole": lambda: StreamQ("MlpPolicy", "CartPole-v1", backend="auto", seed=0),
    "q_cnn_minatar_breakout": _minatar_q,
}
#: the observation shape each model must have (the 1-D ones with the time feature appended)
EXPECTED_OBS_SHAPES = {
    "ac_gaussian_pendulum": (4,),
    "ac_softmax_cartpole": (5,),
    "q_mlp_cartpole": (4,),
    "q_cnn_minatar_breakout": (4, 10, 10),
}


@cache
def trained(name: str) -> tuple[Any, np.ndarray]:
    """A briefly trained model and ``N_OBS`` raw observations collected from its own training env."""
    model = BUILDERS[name]()
    model.learn(N_TRAIN_STEPS)
    return model, collect_raw_observations(model, N_OBS)


def collect_raw_observations(model: Any, n: int) -> np.ndarray:
    """Run the model's training env (raw observations, plus the time feature) with random actions."""
    env = model.get_env()
    env.action_space.seed(0)
    obs = env.reset()
    out = []
    while len(out) < n:
        out.append(np.array(obs[0], dtype=np.float32))
        obs, _, _, _ = env.step(np.array([env.action_space.sample()]))
    batch = np.stack(out)
    assert batch.shape == (n, *model.policy.observation_space.shape)
    return batch


def onnx_actions(path: Path, obs: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (action,) = session.run(["action"], {"observation": obs.astype(np.float32)})
    return action


def torchscript_actions(path: Path, obs: np.ndarray) -> np.ndarray:
    loaded = torch.jit.load(str(path))
    with torch.no_grad():
        return loaded(torch.as_tensor(obs, dtype=torch.float32)).numpy()


def assert_same_actions(actual: np.ndarray, expected: np.ndarray, action_space: spaces.Space) -> float:
    """Box: float32 within ``ATOL``; Discrete: int64, exactly equal. Returns max |Δ|."""
    assert actual.shape == expected.shape
    if isinstance(action_space, spaces.Discrete):
        assert actual.dtype == np.int64
        np.testing.assert_array_equal(actual, expected)
        return 0.0
    assert actual.dtype == np.float32
    np.testing.assert_allclose(actual, expected, rtol=0.0, atol=ATOL)
    return float(np.abs(actual.astype(np.float64) - expected.astype(np.float64)).max())


# ---------------------------------------------------------------------------------------------- equivalence
@pytest.mark.parametrize("name", list(BUILDERS))
def test_exported_files_match_predict(name: str, tmp_path: Path) -> None:
    model, obs = trained(name)
    policy = model.policy
    assert tuple(policy.observation_space.shape) == EXPECTED_OBS_SHAPES[name]
    expected, _ = model.predict(obs, deterministic=True)

    # the inputs are raw and the normalization is far from the identity on them ...
    normalizer = policy.obs_normalizer
    assert int(normalizer.count[0]) >= N_TRAIN_STEPS
    with torch.no_grad():
        normalized = normalizer(torch.as_tensor(obs)).numpy()
    assert np.abs(normalized - obs).max() > 0.1
    # ... and leaving it out changes the actions: the comparisons below would notice a missing normalization
    unnormalized = deterministic_policy_module(policy)
    unnormalized.obs_normalizer = nn.Identity()
    with torch.no_grad():
        without_norm = unnormalized(torch.as_tensor(obs)).numpy()
    assert np.abs(without_norm.astype(np.float64) - expected).max() > 1e-3

    with torch.no_grad():
        module_actions = deterministic_policy_module(policy)(torch.as_tensor(obs)).numpy()
    assert_same_actions(module_actions, expected, policy.action_space)

    onnx_path = export(model, tmp_path / "policy.onnx")
    assert onnx_path == tmp_path / "policy.onnx" and onnx_path.is_file()
    onnx.checker.check_model(str(onnx_path), full_check=True)
    delta_onnx = assert_same_actions(onnx_actions(onnx_path, obs), expected, policy.action_space)

    ts_path = export(model, tmp_path / "policy.pt")
    delta_ts = assert_same_actions(torchscript_actions(ts_path, obs), expected, policy.action_space)
    print(f"{name}: max |Δ| onnx={delta_onnx:.3g} torchscript={delta_ts:.3g}")


def test_gaussian_actions_are_clipped_to_the_action_space(tmp_path: Path) -> None:
    model, obs = trained("ac_gaussian_pendulum")
    policy = copy.deepcopy(model.policy)
    space = policy.action_space
    with torch.no_grad():  # means far beyond the bounds [-2, 2], in both directions
        policy.action_net.weight.mul_(100.0)
    expected, _ = policy.predict(obs, deterministic=True)
    with torch.no_grad():
        unclipped = deterministic_policy_module(policy).head_output(torch.as_tensor(obs))
    assert unclipped.min() < -2.5 and unclipped.max() > 2.5
    for name in ("policy.onnx", "policy.pt"):
        path = export(policy, tmp_path / name)
        actions = onnx_actions(path, obs) if name.endswith(".onnx") else torchscript_actions(path, obs)
        assert_same_actions(actions, expected, space)
        assert actions.min() == space.low[0] and actions.max() == space.high[0]


# ---------------------------------------------------------------------------------------------- the files
def test_onnx_file_runs_with_onnxruntime_and_numpy_only(tmp_path: Path) -> None:
    model, obs = trained("ac_gaussian_pendulum")
    path = export(model, tmp_path / "policy.onnx")
    np.save(tmp_path / "obs.npy", obs)
    script = textwrap.dedent(
        """
        import sys

        for blocked in ("torch", "stable_baselines3", "sb3_stream", "gymnasium"):
            sys.modules[blocked] = None  # any import of them now raises ImportError
        import numpy as np
        import onnxruntime as ort

        try:
            import torch  # noqa: F401
        except ImportError:
            pass
        else:
            raise SystemExit("torch could be imported")
        session = ort.InferenceSession(sys.argv[1], providers=["CPUExecutionProvider"])
        assert [i.name for i in session.get_inputs()] == ["observation"]
        assert [o.name for o in session.get_outputs()] == ["action"]
        (action,) = session.run(None, {"observation": np.load(sys.argv[2])})
        np.save(sys.argv[3], action)
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "stable_baselines3", "sb3_stream"))
        assert all(sys.modules[m] is None for m in loaded), loaded
        print("ok")
        """
    )
    result = subprocess.run(
        [sys.executable, "-I", "-c", script, str(path), str(tmp_path / "obs.npy"), str(tmp_path / "act.npy")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
    expected, _ = model.predict(obs, deterministic=True)
    assert_same_actions(np.load(tmp_path / "act.npy"), expected, model.policy.action_space)


def test_graph_interface_and_dynamic_batch(tmp_path: Path) -> None:
    model, obs = trained("q_mlp_cartpole")
    path = export(model, tmp_path / "nested" / "dir" / "policy.onnx")  # parent directories are created
    graph = onnx.load(str(path)).graph
    (inp,) = graph.input
    (out,) = graph.output
    assert inp.name == "observation" and out.name == "action"
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert out.type.tensor_type.elem_type == onnx.TensorProto.INT64
    dims = inp.type.tensor_type.shape.dim
    assert dims[0].dim_param and not dims[0].dim_value  # symbolic batch axis
    assert [d.dim_value for d in dims[1:]] == list(model.policy.observation_space.shape)

    ts_path = export(model, tmp_path / "policy.ts")
    for batch in (1, 3, 257):
        expected, _ = model.predict(obs[:batch], deterministic=True)
        np.testing.assert_array_equal(onnx_actions(path, obs[:batch]), expected)
        np.testing.assert_array_equal(torchscript_actions(ts_path, obs[:batch]), expected)


def test_format_from_suffix_or_argument(tmp_path: Path) -> None:
    model, obs = trained("q_mlp_cartpole")
    expected, _ = model.predict(obs[:10], deterministic=True)
    for name in ("policy.pt", "policy.ts", "policy.PT"):
        np.testing.assert_array_equal(torchscript_actions(export(model, tmp_path / name), obs[:10]), expected)
    onnx_path = export(model, tmp_path / "policy.bin", format="onnx")
    np.testing.assert_array_equal(onnx_actions(onnx_path, obs[:10]), expected)
    ts_path = export(model, str(tmp_path / "policy.onnx.keep"), format="TorchScript")
    np.testing.assert_array_equal(torchscript_actions(ts_path, obs[:10]), expected)
    # the policy alone is accepted as well
    np.testing.assert_array_equal(onnx_actions(export(model.policy, tmp_path / "p.onnx"), obs[:10]), expected)


@pytest.mark.parametrize("algo", ["StreamAC", "StreamQ"])
def test_exported_module_is_frozen(tmp_path: Path, algo: str) -> None:
    if algo == "StreamAC":
        model: Any = StreamAC("MlpPolicy", "Pendulum-v1", backend="auto", seed=1)
    else:
        model = StreamQ("MlpPolicy", "CartPole-v1", backend="auto", seed=1)
    model.learn(400)
    obs = collect_raw_observations(model, 200)
    module = deterministic_policy_module(model.policy)
    path = export(model, tmp_path / "policy.onnx")
    assert not module.training
    assert all(not p.requires_grad for p in module.parameters())
    assert all(p.requires_grad for p in model.policy.parameters())  # the live policy is left alone
    policy_storage = {t.data_ptr() for t in [*model.policy.parameters(), *model.policy.buffers()]}
    assert policy_storage.isdisjoint(t.data_ptr() for t in [*module.parameters(), *module.buffers()])
    module_state = copy.deepcopy(module.state_dict())
    policy_state = copy.deepcopy(model.policy.state_dict())
    before, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(onnx_actions(path, obs), before, rtol=0.0, atol=ATOL)

    model.learn(400, reset_num_timesteps=False)
    # training changed the policy and its normalization statistics ...
    changed = [k for k, v in model.policy.state_dict().items() if not torch.equal(v, policy_state[k])]
    assert "obs_normalizer.count" in changed and len(changed) > 3
    # ... but not the exported module
    for key, value in module.state_dict().items():
        assert torch.equal(value, module_state[key]), key
    with torch.no_grad():
        frozen = module(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(frozen, before, rtol=0.0, atol=ATOL)
    np.testing.assert_allclose(onnx_actions(path, obs), before, rtol=0.0, atol=ATOL)
    if algo == "StreamAC":
        after, _ = model.predict(obs, deterministic=True)
        assert np.abs(after - before).max() > 1e-3


def test_q_ties_go_to_the_lowest_action(tmp_path: Path) -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    head = model.policy.q_net[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(0.5)  # all actions tie
    obs = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(expected, 0)
    np.testing.assert_array_equal(onnx_actions(export(model, tmp_path / "q.onnx"), obs), expected)
    np.testing.assert_array_equal(torchscript_actions(export(model, tmp_path / "q.pt"), obs), expected)


# ---------------------------------------------------------------------------------------------- errors
def test_stream_td_has_no_action_to_export(tmp_path: Path) -> None:
    model = StreamTD("MlpPolicy", "CartPole-v1", seed=0)
    for target in (model, model.policy):
        with pytest.raises(ValueError, match=r"no action to export.*predict_value"):
            export(target, tmp_path / "td.onnx")
    with pytest.raises(ValueError, match="no action to export"):
        deterministic_policy_module(model.policy)
    assert not (tmp_path / "td.onnx").exists()


@pytest.mark.parametrize("name", ["policy.zip", "policy", "policy.onnx.tmp"])
def test_unknown_suffix_is_refused(tmp_path: Path, name: str) -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    with pytest.raises(ValueError, match=r"\.onnx.*\.pt.*\.ts"):
        export(model, tmp_path / name)
    assert list(tmp_path.iterdir()) == []


def test_unknown_format_is_refused(tmp_path: Path) -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    with pytest.raises(ValueError, match=r"Unknown export format 'tflite'.*'onnx'.*'torchscript'"):
        export(model, tmp_path / "policy.onnx", format="tflite")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("where", ["weight", "normalizer"])
def test_non_finite_state_is_refused(tmp_path: Path, where: str) -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    with torch.no_grad():
        if where == "weight":
            model.policy.q_net[1].weight[0, 0] = float("nan")
        else:
            model.policy.obs_normalizer.mean[0] = float("inf")
    for name in ("policy.onnx", "policy.pt"):
        with pytest.raises(ValueError, match="NaN or Inf"):
            export(model, tmp_path / name)
    assert list(tmp_path.iterdir()) == []


def test_unsupported_policy_is_refused() -> None:
    model = StreamQ("MlpPolicy", "CartPole-v1", seed=0)
    policy = copy.deepcopy(model.policy)
    del policy.obs_normalizer
    with pytest.raises(TypeError, match="obs_normalizer"):
        deterministic_policy_module(policy)
    with pytest.raises(TypeError, match="supported are"):
        deterministic_policy_module(nn.Linear(2, 2))  # type: ignore[arg-type]
