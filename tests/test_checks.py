"""Tests of the argument checks: rejected policy_kwargs, unknown keywords, "did you mean" hints."""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
import pytest
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_stream.common.checks import KEYWORD_ALIASES, check_keywords, check_policy_kwargs, suggest_keyword


class StreamAC:
    """Stand-in for an algorithm using the intended one-line integration."""

    def __init__(
        self,
        policy: str = "MlpPolicy",
        learning_rate: float = 1.0,
        lamda: float = 0.8,
        entropy_coef: float = 0.01,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        check_keywords(type(self).__name__, kwargs, inspect.signature(type(self).__init__).parameters)


class StreamSARSA(StreamAC):
    pass


REJECTED = [  # key, value, fragments the message must hold (the replacement switch or "no replacement")
    ("optimizer_class", object, ["`optimizer=`", "'AdaptiveObGD'"]),
    ("optimizer_kwargs", {"eps": 1e-8}, ["`optimizer_kwargs=`", "`lamda=`"]),
    ("log_std_init", 0.0, ["softplus", "no replacement"]),
    ("use_sde", True, ["gSDE", "no replacement"]),
    ("full_std", True, ["no replacement"]),
    ("use_expln", True, ["no replacement"]),
    ("squash_output", True, ["no replacement"]),
    ("ortho_init", True, ["`sparse_init=True/False`"]),
    ("share_features_extractor", True, ["separate actor and critic", "no replacement"]),
    ("normalize_images", True, ["Welford", "`normalize_observations=`"]),
    ("layer_norm", False, ["pass `layer_norm=` to StreamAC(...)"]),
    ("sparse_init", False, ["pass `sparse_init=` to StreamAC(...)"]),
    ("actor_kappa", 2.0, ["pass `actor_kappa=` to StreamAC(...)"]),
    ("critic_kappa", 2.0, ["pass `critic_kappa=` to StreamAC(...)"]),
    ("kappa", 2.0, ["pass `actor_kappa=` / `critic_kappa=` to StreamAC(...)"]),
    ("normalize_observations", False, ["pass `normalize_observations=` to StreamAC(...)"]),
    ("time_feature", True, ["pass `time_feature=` to StreamAC(...)"]),
    ("dueling", True, ["dueling", "no replacement"]),
    ("n_quantiles", 25, ["no replacement"]),
    ("n_outputs", 3, ["action space", "no replacement"]),
    ("net_arch", [64, dict(pi=[64], vf=[64])], ["old SB3 shared-layer format", "dict(pi=[...], vf=[...])"]),
]


@pytest.mark.parametrize(("key", "value", "fragments"), REJECTED, ids=[r[0] for r in REJECTED])
def test_rejected_policy_kwargs(key: str, value: Any, fragments: list[str]) -> None:
    with pytest.raises(ValueError, match=f"'{key}'") as info:
        check_policy_kwargs("StreamAC", {key: value})
    for fragment in fragments:
        assert fragment in str(info.value)


@pytest.mark.parametrize(
    ("key", "fragment"),
    [("kappa", "pass `kappa=` to StreamQ(...)"), ("actor_kappa", "pass `kappa=` to StreamQ(...)")],
)
def test_kappa_replacement_follows_the_algorithm(key: str, fragment: str) -> None:
    with pytest.raises(ValueError, match=key) as info:
        check_policy_kwargs("StreamQ", {key: 2.0})
    assert fragment in str(info.value)


@pytest.mark.parametrize(
    ("algo", "policy_kwargs"),
    [
        ("StreamAC", None),
        ("StreamAC", {}),
        ("StreamAC", {"net_arch": [64, 64]}),
        ("StreamAC", {"net_arch": dict(pi=[64], vf=[32, 32])}),
        ("StreamQ", {"net_arch": [128]}),
        ("StreamTD", {"activation_fn": nn.ReLU, "sparsity": 0.0}),
        ("StreamSARSA", {"features_extractor_class": FlattenExtractor, "features_extractor_kwargs": {}}),
        ("StreamAC", {"share_features_extractor": False, "normalize_images": False, "ortho_init": False}),
        ("StreamAC", {"sparsity": np.float32(0.5)}),
        ("StreamQ", {"normalize_images": False}),
    ],
)
def test_accepted_policy_kwargs(algo: str, policy_kwargs: dict[str, Any] | None) -> None:
    check_policy_kwargs(algo, policy_kwargs)


@pytest.mark.parametrize("key", ["share_features_extractor", "ortho_init"])
def test_actor_critic_only_keys_are_rejected_for_single_network_policies(key: str) -> None:
    # StreamQPolicy has neither argument: even the harmless False value would fail in the policy itself
    with pytest.raises(ValueError, match=key):
        check_policy_kwargs("StreamQ", {key: False})


@pytest.mark.parametrize(
    ("algo", "net_arch"),
    [("StreamQ", dict(pi=[64], vf=[64])), ("StreamAC", dict(qf=[64])), ("StreamAC", [64, 0]), ("StreamTD", 64)],
)
def test_invalid_net_arch(algo: str, net_arch: Any) -> None:
    with pytest.raises(ValueError, match="invalid net_arch"):
        check_policy_kwargs(algo, {"net_arch": net_arch})


@pytest.mark.parametrize("sparsity", [-0.1, 1.0, 1.5, float("nan"), "0.9", True, None])
def test_invalid_sparsity(sparsity: Any) -> None:
    with pytest.raises(ValueError, match=r"invalid sparsity=.*expected a number in \[0, 1\)"):
        check_policy_kwargs("StreamAC", {"sparsity": sparsity})


def test_sparsity_without_sparse_init_is_rejected() -> None:
    check_policy_kwargs("StreamQ", {"sparsity": 0.5}, sparse_init=True)
    with pytest.raises(ValueError, match="'sparsity': it only applies to SparseInit: set `sparse_init=True`"):
        check_policy_kwargs("StreamQ", {"sparsity": 0.5}, sparse_init=False)


def test_unknown_policy_kwarg_did_you_mean() -> None:
    with pytest.raises(
        ValueError, match=r"'sparsty': unknown key: did you mean 'sparsity'\? accepted keys are net_arch"
    ):
        check_policy_kwargs("StreamAC", {"sparsty": 0.9})
    with pytest.raises(ValueError, match=r"did you mean StreamQ\(normalize_observations=\.\.\.\)\?"):
        check_policy_kwargs("StreamQ", {"normalize_obs": True})
    with pytest.raises(
        ValueError, match="'foo': unknown key: accepted keys are net_arch, activation_fn, sparsity"
    ) as e:
        check_policy_kwargs("StreamAC", {"foo": 1})
    assert "did you mean" not in str(e.value)


def test_all_policy_kwarg_problems_are_reported() -> None:
    with pytest.raises(ValueError, match=r"StreamAC cannot honour these policy_kwargs: 'use_sde': .*; 'kappa': "):
        check_policy_kwargs("StreamAC", {"net_arch": [64], "use_sde": True, "kappa": 1.0})


@pytest.mark.parametrize(("alias", "target"), sorted(KEYWORD_ALIASES.items()))
def test_suggest_keyword_aliases(alias: str, target: str) -> None:
    candidates = ["gamma", "policy", *sorted(set(KEYWORD_ALIASES.values()))]
    assert suggest_keyword(alias, candidates) == target
    assert suggest_keyword(alias, [c for c in candidates if c != target]) != target


def test_suggest_keyword_only_candidates() -> None:
    assert suggest_keyword("lambda", ["gamma", "kappa"]) is None
    assert suggest_keyword("tau", ["lamda", "kappa", "exploration_fraction"]) is None  # StreamQ: no entropy_coef
    assert suggest_keyword("LAMBDA", ["lamda"]) == "lamda"
    assert suggest_keyword("learnig_rate", iter(["gamma", "learning_rate"])) == "learning_rate"
    assert suggest_keyword("n_envs", ["n_envs_", "env"]) is None
    assert suggest_keyword("xyz", ["gamma", "lamda"]) is None


def test_check_keywords_messages() -> None:
    with pytest.raises(TypeError) as info:
        StreamAC(**{"lambda": 0.9})  # as from a YAML config: `lambda` cannot be written as a keyword
    assert str(info.value) == "StreamAC() got an unexpected keyword argument 'lambda': did you mean 'lamda'?"
    with pytest.raises(TypeError) as info:
        StreamSARSA(ent_coef=0.01)
    assert (
        str(info.value) == "StreamSARSA() got an unexpected keyword argument 'ent_coef': did you mean 'entropy_coef'?"
    )
    with pytest.raises(TypeError) as info:
        StreamAC(qwertz=1)
    expected = "Accepted keyword arguments: policy, learning_rate, lamda, entropy_coef"
    assert str(info.value) == f"StreamAC() got an unexpected keyword argument 'qwertz'. {expected}"
    with pytest.raises(TypeError) as info:
        StreamAC(**{"lambda": 0.9, "qwertz": 1})
    assert str(info.value) == (
        f"StreamAC() got unexpected keyword arguments 'lambda': did you mean 'lamda'?; 'qwertz'. {expected}"
    )


def test_check_keywords_accepts_and_special_cases() -> None:
    StreamAC(lamda=0.9, entropy_coef=0.0, _init_setup_model=False)
    check_keywords("StreamQ", {"gamma": 0.9}, ["gamma"])
    with pytest.raises(TypeError, match="'kwargs'"):  # **kwargs is not itself an accepted name
        StreamAC(kwargs={})
    with pytest.raises(TypeError, match=r"'n_envs': stream algorithms learn from a single environment") as info:
        StreamAC(n_envs=4)
    assert "Accepted" not in str(info.value)
