"""Checkpoints of :func:`bq.pg.optimize`: the state after a completed update, and its resume.

A checkpoint holds the history so far, every random state the loop uses (its generator's and
torch's global one), the state of the run's parts that keep one between updates (the sampler,
the estimator, the evaluation and the update rule, where they follow torch's ``state_dict`` /
``load_state_dict`` protocol: :func:`stateful`) and a fingerprint of the run's configuration:
the caller's own description and the loop's (parameters, sample size, learning rates, schedule,
update rule, estimator and Fisher source, by value or by type, never by an address). A resume
checks the fingerprint and continues to exactly the result of an uninterrupted run. Writes are
atomic.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import json
import os
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from bq.exceptions import InputDataError
from bq.pg.history import HISTORY_FIELDS, History

__all__ = [
    "CHECKPOINT_FORMAT",
    "Checkpoint",
    "CheckpointNotFoundError",
    "Snapshot",
    "describe",
    "interrupts_held",
    "load",
    "plain_fingerprint",
    "save",
    "stateful",
]


#: the first entry of every checkpoint: what wrote it and in which layout
CHECKPOINT_FORMAT = "bq.pg.optimize checkpoint, version 3"

#: the layout before the parts' states (read as one with no states)
PREVIOUS_FORMAT = "bq.pg.optimize checkpoint, version 2"


class CheckpointNotFoundError(InputDataError, FileNotFoundError):
    """``resume=True`` with no checkpoint file to resume from."""


def stateful(parts: dict[str, object]) -> dict[str, object]:
    """The entries of ``parts`` that keep a state between updates: those with ``state_dict()``
    and ``load_state_dict(state)`` (torch's protocol). ``state_dict()`` must return plain
    containers (dicts, lists, numbers, strings, tensors) that later updates do not change
    (copies, or tensors never modified in place), so that the snapshot of one update stays
    that update's."""
    return {
        name: part
        for name, part in parts.items()
        if callable(getattr(part, "state_dict", None))
        and callable(getattr(part, "load_state_dict", None))
    }


@dataclass
class Snapshot:
    """The loop's state after its last completed update (what a checkpoint resumes): its random
    states and the ``state_dict()`` of each stateful part (:func:`stateful`)."""

    update: int
    generator: Tensor | None
    torch_rng: Tensor
    states: dict = field(default_factory=dict)

    @classmethod
    def take(
        cls, update: int, generator: torch.Generator | None, parts: dict | None = None
    ) -> Snapshot:
        state = None if generator is None else generator.get_state()
        states = {name: part.state_dict() for name, part in (parts or {}).items()}
        return cls(update, state, torch.get_rng_state(), states)

    def restore(self, generator: torch.Generator | None, parts: dict | None = None) -> None:
        if generator is not None and self.generator is not None:
            generator.set_state(self.generator)
        torch.set_rng_state(self.torch_rng)
        for name, part in (parts or {}).items():  # a copy: the part may change it in place
            part.load_state_dict(copy.deepcopy(self.states[name]))


def _one_line(text: object) -> str:
    lines = str(text).strip().splitlines()
    return lines[0].strip() if lines else ""


def plain_fingerprint(fingerprint: dict | None) -> dict:
    """The caller's configuration as plain JSON values (tuples become lists)."""
    if fingerprint is None:
        return {}
    if not isinstance(fingerprint, dict):
        raise InputDataError(
            f"Expected `fingerprint` to be a dict, got {type(fingerprint).__name__}."
        )
    try:
        return json.loads(json.dumps(fingerprint, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InputDataError(
            f"Expected `fingerprint` to hold plain JSON values, got {fingerprint!r}."
        ) from exc


def describe(obj: object) -> object:
    """A stable description: a dataclass by its fields (but those whose metadata says
    ``fingerprint=False``: where the work runs, a state that changes along the run), a function
    by its name, a tensor by its values (or hash), anything else by its type (never by an
    address that changes per process)."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, Tensor):
        return _digest(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = ", ".join(
            f"{f.name}={describe(getattr(obj, f.name))}"
            for f in dataclasses.fields(obj)
            if f.metadata.get("fingerprint", True)
        )
        return f"{type(obj).__qualname__}({fields})"
    if callable(obj) and hasattr(obj, "__qualname__"):
        return obj.__qualname__
    return type(obj).__qualname__


def _digest(tensor: Tensor) -> object:
    """A small tensor's values, or a large one's shape and hash."""
    tensor = tensor.detach().cpu().contiguous()
    if tensor.numel() <= 8:
        return tensor.tolist()
    digest = hashlib.sha256(tensor.numpy().tobytes()).hexdigest()[:16]
    return f"{tuple(tensor.shape)} tensor, sha256 {digest}"


def _mismatches(stored: dict, current: dict) -> list[str]:
    return [
        f"{key}={stored.get(key, '(unset)')}, not {current.get(key, '(unset)')}"
        for key in dict.fromkeys([*current, *stored])
        if stored.get(key) != current.get(key)
    ]


def save(path: Path, snapshot: Snapshot, history: History, fingerprint: dict) -> None:
    """Write the state after update ``snapshot.update`` atomically (temporary file, then
    ``os.replace``): a kill during the write leaves the previous checkpoint whole."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "update": snapshot.update,
        "history": {name: list(getattr(history, name)) for name in HISTORY_FIELDS},
        "generator": snapshot.generator,
        "torch_rng": snapshot.torch_rng,
        "states": snapshot.states,
        "fingerprint": fingerprint,
    }
    tmp = path.with_name(path.name + ".tmp")
    with interrupts_held():  # Ctrl-C inside torch.save breaks its writer: held till the end
        try:
            with open(tmp, "wb") as file:
                torch.save(state, file)
                file.flush()
                os.fsync(file.fileno())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def interrupts_held():
    """Hold a Ctrl-C (SIGINT) that arrives inside the block and raise its
    ``KeyboardInterrupt`` when the block ends: a signal inside ``torch.save`` surfaces from its
    C++ writer as a ``RuntimeError`` and leaves no file. Only in the main thread, and only
    where SIGINT raises ``KeyboardInterrupt`` (an ignored or custom handler is left alone)."""
    main = threading.current_thread() is threading.main_thread()
    if not main or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    held = []
    signal.signal(signal.SIGINT, lambda number, frame: held.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if held:
        raise KeyboardInterrupt


def load(
    path: Path | None, fingerprint: dict, num_updates: int, parts: tuple[str, ...] = ()
) -> tuple[Snapshot, History]:
    """The checkpoint at ``path``, checked against this run's configuration and the names of
    its stateful ``parts`` (a checkpoint must hold a state for each of them, and no other)."""
    if path is None:
        raise CheckpointNotFoundError(
            "No checkpoint to resume from: `resume=True` needs a `checkpoint` path."
        )
    if not path.is_file():
        raise CheckpointNotFoundError(f"No checkpoint to resume from at {path}.")
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # truncated, corrupted or not a torch file at all
        reason = _one_line(exc).split(". ")[0][:120]
        raise InputDataError(
            f"Checkpoint {path} cannot be read (truncated or corrupted): {reason}"
        ) from exc
    if not isinstance(state, dict) or state.get("format") not in (
        CHECKPOINT_FORMAT,
        PREVIOUS_FORMAT,
    ):
        raise InputDataError(f"{path} is not a checkpoint written by `bq.pg.optimize`.")
    try:
        stored, done = state["fingerprint"], state["update"]
        history = History(**{name: list(state["history"][name]) for name in HISTORY_FIELDS})
        states = state.get("states", {})
        snapshot = Snapshot(done, state["generator"], state["torch_rng"], states)
        consistent = isinstance(stored, dict) and history.completed == done
        consistent = consistent and len(history.theta) == done + 1 and isinstance(states, dict)
    except (KeyError, TypeError, AttributeError):
        consistent = False
    if not consistent:
        raise InputDataError(f"Checkpoint {path} is incomplete or inconsistent (corrupted).")
    for group in ("config", "loop"):  # the caller's names first: they say it best
        wrong = _mismatches(stored.get(group, {}), fingerprint[group])
        if wrong:
            raise InputDataError(f"Checkpoint {path} was written by a run with {'; '.join(wrong)}.")
    if sorted(snapshot.states) != sorted(parts):
        older = state["format"] == PREVIOUS_FORMAT
        raise InputDataError(
            f"Checkpoint {path} holds the states of {sorted(snapshot.states) or 'no parts'}, "
            f"but this run's stateful parts are {sorted(parts) or 'none'}: "
            + (
                "it was written before the parts' states were kept (layout version 2), and "
                "this run cannot resume from it; rerun from the beginning."
                if older
                else "it was written by another sampler, estimator, evaluation or update rule."
            )
        )
    if done > num_updates:
        raise InputDataError(
            f"Checkpoint {path} holds {done} completed updates, more than "
            f"`num_updates` = {num_updates}."
        )
    return snapshot, history


@dataclass(frozen=True)
class Checkpoint:
    """Where and how often the loop saves its state, and the fingerprint a resume must match.

    Attributes:
        path: the checkpoint file, or ``None`` for no checkpoints.
        every: save after every ``every``-th completed update.
        fingerprint: ``{"config": the caller's description, "loop": the loop's}``.
    """

    path: Path | None
    every: int
    fingerprint: dict

    def load(self, num_updates: int, parts: tuple[str, ...] = ()) -> tuple[Snapshot, History]:
        """The state saved at :attr:`path`, checked against :attr:`fingerprint` and the names
        of the run's stateful ``parts`` (see :func:`load`)."""
        return load(self.path, self.fingerprint, num_updates, parts)

    def save(self, snapshot: Snapshot, history: History) -> None:
        """Save the state now (nothing without a :attr:`path`)."""
        if self.path is not None:
            save(self.path, snapshot, history, self.fingerprint)

    def after_update(self, snapshot: Snapshot, history: History) -> None:
        """Save when ``snapshot.update`` completed updates are a multiple of :attr:`every`."""
        if snapshot.update % self.every == 0:
            self.save(snapshot, history)

    def at_end(self, snapshot: Snapshot, history: History) -> None:
        """Save the end of the run unless :meth:`after_update` just did (for a longer resumed
        run); a run that ended before its first update saves its start."""
        if snapshot.update % self.every != 0 or snapshot.update == 0:
            self.save(snapshot, history)
