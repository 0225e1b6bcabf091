"""
Argument checks that turn settings the stream algorithms cannot honour into errors instead of silently
dropping them: unknown algorithm keywords (with a "did you mean" hint, SB3 / paper aliases included) and
``policy_kwargs`` keys that SB3 policies accept but the stream policies do not.
"""

from __future__ import annotations

import difflib
import inspect
import numbers
from collections.abc import Iterable, Mapping
from typing import Any

#: ``policy_kwargs`` keys the stream policies honour
ACCEPTED_POLICY_KWARGS = (
    "net_arch",
    "activation_fn",
    "sparsity",
    "features_extractor_class",
    "features_extractor_kwargs",
)
#: ``policy_kwargs`` keys accepted only when set to the value that is used anyway
_FIXED_POLICY_KWARGS = {"share_features_extractor": False, "normalize_images": False, "ortho_init": False}
#: algorithm arguments that must not be passed through ``policy_kwargs``
_ALGORITHM_ARGS = (
    "layer_norm",
    "sparse_init",
    "actor_kappa",
    "critic_kappa",
    "kappa",
    "normalize_observations",
    "obs_statistics",
    "time_feature",
)
_GAUSSIAN_ONLY = ("log_std_init", "use_sde", "full_std", "use_expln", "squash_output")
_NO_REPLACEMENT = "there is no replacement setting"

#: SB3 / paper spellings of this package's argument names
KEYWORD_ALIASES = {
    "lambda": "lamda",
    "lam": "lamda",
    "gae_lambda": "lamda",
    "trace_decay": "lamda",
    "ent_coef": "entropy_coef",
    "entropy_coeff": "entropy_coef",
    "tau": "entropy_coef",
    "kappa_actor": "actor_kappa",
    "policy_kappa": "actor_kappa",
    "kappa_critic": "critic_kappa",
    "value_kappa": "critic_kappa",
    "lr": "learning_rate",
    "alpha": "learning_rate",
    "step_size": "learning_rate",
    "exploration_final_epsilon": "exploration_final_eps",
    "normalize": "normalize_observations",
    "normalize_obs": "normalize_observations",
    "norm_obs": "normalize_observations",
    "norm_reward": "scale_rewards",
    "normalize_reward": "scale_rewards",
    "reward_scaling": "scale_rewards",
}
#: keywords without a counterpart, with the explanation given instead of a hint
KEYWORD_NOTES = {
    "n_envs": "stream algorithms learn from a single environment, one transition at a time "
    "(pass a Gymnasium env or a VecEnv with one env; run seeds as separate processes)",
}


def suggest_keyword(name: str, candidates: Iterable[str]) -> str | None:
    """
    The accepted name most likely meant by ``name``: a known SB3 / paper alias (``lambda`` → ``lamda``,
    ``ent_coef`` → ``entropy_coef``, ...) or else the closest spelling (``difflib``, cutoff 0.6).

    :param name: the unrecognized keyword
    :param candidates: the accepted names; only one of these is ever returned
    :return: the suggested name, or ``None`` when nothing is close enough
    """
    names = list(candidates)
    if name in KEYWORD_NOTES:
        return None
    alias = KEYWORD_ALIASES.get(name, KEYWORD_ALIASES.get(name.lower()))
    if alias in names:
        return alias
    matches = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    return matches[0] if matches else None


def _keyword_names(accepted: Iterable[str] | Mapping[str, Any]) -> list[str]:
    """Names from an iterable or from ``inspect.signature(...).parameters`` (``self``, ``*args``, ``**kw`` left out)."""
    if isinstance(accepted, Mapping):
        kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        names = [n for n, p in accepted.items() if not isinstance(p, inspect.Parameter) or p.kind in kinds]
    else:
        names = list(accepted)
    return [n for n in names if n != "self"]


def check_keywords(cls_name: str, kwargs: Mapping[str, Any], accepted: Iterable[str] | Mapping[str, Any]) -> None:
    """
    Raise ``TypeError`` (as Python does) for the keys of ``kwargs`` that are not accepted, each with a
    "did you mean" hint when there is one, else the list of accepted (public) names. Meant for
    ``check_keywords(type(self).__name__, kwargs, inspect.signature(type(self).__init__).parameters)``.

    :param cls_name: the class named in the message
    :param kwargs: the keyword arguments received (typically an ``__init__``'s ``**kwargs``)
    :param accepted: the accepted names, or a signature's ``parameters`` mapping
    """
    names = _keyword_names(accepted)
    unknown = [key for key in kwargs if key not in names]
    if not unknown:
        return
    problems, hinted = [], True
    for key in unknown:
        hint = suggest_keyword(key, names)
        if key in KEYWORD_NOTES:
            problems.append(f"{key!r}: {KEYWORD_NOTES[key]}")
        elif hint is not None:
            problems.append(f"{key!r}: did you mean {hint!r}?")
        else:
            problems.append(repr(key))
            hinted = False
    what = "unexpected keyword arguments" if len(unknown) > 1 else "an unexpected keyword argument"
    message = f"{cls_name}() got {what} " + "; ".join(problems)
    if not hinted:
        message += ". Accepted keyword arguments: " + ", ".join(n for n in names if not n.startswith("_"))
    raise TypeError(message)


def _check_net_arch(algo: str, net_arch: Any) -> str | None:
    """The problem with ``net_arch`` for ``algo``, or ``None``."""
    allowed = "a list of layer sizes" + (" or dict(pi=[...], vf=[...])" if algo == "StreamAC" else "")

    def is_sizes(value: Any) -> bool:
        return isinstance(value, (list, tuple)) and all(
            isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in value
        )

    if isinstance(net_arch, (list, tuple)) and any(isinstance(layer, dict) for layer in net_arch):
        return f"the old SB3 shared-layer format (a list holding dicts) is not supported: use {allowed}"
    if net_arch is None or is_sizes(net_arch):
        return None
    is_pi_vf = isinstance(net_arch, dict) and set(net_arch) <= {"pi", "vf"}
    if algo == "StreamAC" and is_pi_vf and all(is_sizes(v) for v in net_arch.values()):
        return None
    return f"invalid net_arch={net_arch!r}: expected {allowed}"


def _rejection(algo: str, key: str, value: Any) -> str | None:
    """Why ``policy_kwargs[key] = value`` is rejected for ``algo`` (and what to use instead), or ``None``."""
    is_ac = algo == "StreamAC"
    if key == "optimizer_class":
        return (
            f"the stream optimizer is chosen with {algo}'s `optimizer=` argument "
            "('ObGD', 'AdaptiveObGD', 'Adam', 'SGD' or a class)"
        )
    if key == "optimizer_kwargs":
        return f"pass them as {algo}'s `optimizer_kwargs=` (γ and λ come from `gamma=` / `lamda=`)"
    if key in _GAUSSIAN_ONLY:
        head = "StreamAC's softplus Gaussian head (its std is initialised by SparseInit)" if is_ac else algo
        return f"gSDE, log-std and squashing options are not supported by {head}; {_NO_REPLACEMENT}"
    if key in _FIXED_POLICY_KWARGS and value == _FIXED_POLICY_KWARGS[key] and (is_ac or key == "normalize_images"):
        return None  # the value used anyway (the single-network policies take only normalize_images)
    if key == "ortho_init":
        return f"initialisation is SparseInit / LeCun: use {algo}'s `sparse_init=True/False`"
    if key == "share_features_extractor":
        why = "Stream AC keeps separate actor and critic networks, each with its own ObGD bound"
        return f"{why if is_ac else algo + ' has a single network'}; {_NO_REPLACEMENT}"
    if key == "normalize_images":
        return (
            f"the paper normalizes observations with running Welford statistics: use {algo}'s `normalize_observations=`"
        )
    if key in _ALGORITHM_ARGS:
        if is_ac and key == "kappa":
            switch = "`actor_kappa=` / `critic_kappa=`"
        elif not is_ac and key in ("actor_kappa", "critic_kappa"):
            switch = "`kappa=`"
        elif key == "obs_statistics":
            switch = "`normalize_observations='per_frame'` or `'per_entry'`"
        else:
            switch = f"`{key}=`"
        why = "it is an algorithm argument (here it would be overridden or ambiguous)"
        return f"{why}: pass {switch} to {algo}(...) instead"
    if key in ("dueling", "n_quantiles"):
        return f"dueling and distributional heads are not supported by {algo}; {_NO_REPLACEMENT}"
    if key == "n_outputs":
        return f"the number of outputs is fixed by the action space; {_NO_REPLACEMENT}"
    if key == "net_arch":
        return _check_net_arch(algo, value)
    if key == "sparsity":
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and 0.0 <= float(value) < 1.0
        return None if ok else f"invalid sparsity={value!r}: expected a number in [0, 1)"
    if key in ACCEPTED_POLICY_KWARGS:
        return None
    hint = suggest_keyword(key, ACCEPTED_POLICY_KWARGS + _ALGORITHM_ARGS)
    did_you_mean = ""
    if hint in ACCEPTED_POLICY_KWARGS:
        did_you_mean = f"did you mean {hint!r}? "
    elif hint is not None:
        did_you_mean = f"did you mean {algo}({hint}=...)? "
    return f"unknown key: {did_you_mean}accepted keys are {', '.join(ACCEPTED_POLICY_KWARGS)}"


def check_policy_kwargs(algo: str, policy_kwargs: Mapping[str, Any] | None, *, sparse_init: bool = True) -> None:
    """
    Raise ``ValueError`` for ``policy_kwargs`` the stream policies of ``algo`` cannot honour, naming each
    rejected key, why, and the setting to use instead. Meant for
    ``check_policy_kwargs(type(self).__name__, policy_kwargs, sparse_init=sparse_init)`` on the user's
    ``policy_kwargs`` (before the algorithm adds its own keys).

    :param algo: the algorithm class name (``"StreamAC"``, ``"StreamQ"``, ``"StreamSARSA"``, ``"StreamTD"``)
    :param policy_kwargs: the user's policy keyword arguments (``None``: nothing to check)
    :param sparse_init: the algorithm's ``sparse_init``: without SparseInit a ``sparsity`` would be ignored
    """
    if not policy_kwargs:
        return
    problems = [f"{key!r}: {why}" for key, value in policy_kwargs.items() if (why := _rejection(algo, key, value))]
    if "sparsity" in policy_kwargs and not sparse_init:
        problems.append("'sparsity': it only applies to SparseInit: set `sparse_init=True` or drop it")
    if problems:
        raise ValueError(f"{algo} cannot honour these policy_kwargs: " + "; ".join(problems))
