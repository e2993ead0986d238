"""The policy files of ``bpg train`` on a gym task, and how to load one back.

A policy file is a ``torch.save``\\d dictionary of plain values (``torch.load(path,
weights_only=True)`` reads it):

* ``"format"``: ``"bpg-policy"``, and ``"version"``: ``1``;
* ``"task"``: the gymnasium id it was trained on (``"CartPole-v1"``);
* ``"class"``: the name of its class in :mod:`policies` (``"CategoricalMLPPolicy"`` or
  ``"GaussianMLPPolicy"``), and ``"arguments"``: the keyword arguments that rebuild it
  (``observation_dim``, ``num_actions`` or ``action_dim``, ``hidden_sizes``, ``activation``);
* ``"state_dict"``: the policy's ``state_dict()`` (float64 tensors);
* ``"info"``: what the run recorded of it (the run's seed, ``"final"`` or ``"best"``, the
  number of updates before it, the mean return of the training episodes run at these
  parameters, its evaluation).

To load one by hand::

    saved = torch.load(path, weights_only=True)
    policy = getattr(policies, saved["class"])(**saved["arguments"])
    policy.load_state_dict(saved["state_dict"])

:func:`load_policy` does the same with checks, and ``bpg evaluate --policy PATH`` measures its
mean return.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

import policies
from bq.exceptions import InputDataError, UnsupportedError

__all__ = ["FORMAT", "VERSION", "load_policy", "policy_arguments", "save_policy"]

FORMAT = "bpg-policy"
VERSION = 1

#: the policy classes a file may hold, and the attributes that rebuild one
_ARGUMENTS = {
    "CategoricalMLPPolicy": ("observation_dim", "num_actions", "hidden_sizes", "activation"),
    "GaussianMLPPolicy": ("observation_dim", "action_dim", "hidden_sizes", "activation"),
}


def policy_arguments(policy: policies.Policy) -> dict:
    """The keyword arguments that rebuild ``policy``'s architecture (plain values)."""
    name = type(policy).__name__
    if name not in _ARGUMENTS:
        raise UnsupportedError(f"Expected a policy among {sorted(_ARGUMENTS)} to save, got {name}.")
    out = {key: getattr(policy, key) for key in _ARGUMENTS[name]}
    out["hidden_sizes"] = list(out["hidden_sizes"])
    return out


def save_policy(path: str | Path, policy: policies.Policy, task: str, info: dict) -> None:
    """Write ``policy`` (trained on the gymnasium id ``task``) to ``path``, atomically.

    Args:
        path: The file (its folder must exist).
        policy: A :class:`policies.CategoricalMLPPolicy` or :class:`policies.GaussianMLPPolicy`.
        task: The gymnasium id.
        info: Plain values stored beside it (``"info"``).
    """
    path = Path(path)
    record = {
        "format": FORMAT,
        "version": VERSION,
        "task": task,
        "class": type(policy).__name__,
        "arguments": policy_arguments(policy),
        "state_dict": {k: v.detach().clone() for k, v in policy.state_dict().items()},
        "info": info,
    }
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "wb") as file:
            torch.save(record, file)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def load_policy(path: str | Path) -> tuple[policies.Policy, dict]:
    """The policy of a file written by :func:`save_policy`, and the file's record.

    Raises:
        InputDataError: The file cannot be read, is not a policy file of ``bpg``, or its
            parameters do not fit its architecture; the message names the file.
    """
    path = Path(path)
    try:
        record = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise InputDataError(f"No policy file at {path}.") from None
    except Exception as exc:
        raise InputDataError(
            f"{path} cannot be read as a policy file ({type(exc).__name__})."
        ) from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise InputDataError(f"{path} is not a policy file of bpg train (no format {FORMAT!r}).")
    if record.get("version") != VERSION or record.get("class") not in _ARGUMENTS:
        raise InputDataError(
            f"{path} holds a policy file of version {record.get('version')!r}, class "
            f"{record.get('class')!r}; expected version {VERSION}, a class among "
            f"{sorted(_ARGUMENTS)}."
        )
    cls = getattr(policies, record["class"])
    try:
        policy = cls(**record["arguments"], generator=torch.Generator().manual_seed(0))
        policy.load_state_dict(record["state_dict"])
    except (TypeError, RuntimeError, InputDataError) as exc:
        raise InputDataError(f"{path}: the parameters do not fit the policy: {exc}") from None
    return policy, record
