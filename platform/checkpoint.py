"""Checkpoints: what a run saves to resume exactly, and loud one-line failures on a corrupt or mismatched file.

A checkpoint (``last.pt``, ``best.pt``) is one ``torch.save`` dict::

    format         CHECKPOINT_FORMAT
    algo_name      cfg.algo.name
    config_hash    tb3nav.platform.config.config_hash(resolved config)
    config         the resolved config (a plain dict)
    loop           the loop's counters (env steps, updates, episodes, pending statistics, best score, ...)
    algorithm      Algorithm.state_dict()
    env_transforms the env transforms' state_dict (e.g. an algorithm's observation normaliser)
    env            the env's own state (``checkpoint_state()``, where the env has one) and the loop's carried
                   tensordict (the next step's input), so that episodes in flight go on as if never stopped
    rng            torch / cuda / numpy / python global states (see capture_rng)
    replay_buffer  the name of the replay-buffer file saved with it (``replay_buffer-<env steps>.pt``), or None

Writes are atomic (:mod:`tb3nav.platform.files`), so a run killed mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torchrl.data import ReplayBuffer

from tb3nav.platform.cli import UserError, one_line
from tb3nav.platform.files import atomic_torch_save

__all__ = [
    "CHECKPOINT_FORMAT",
    "BUFFER_FORMAT",
    "CheckpointError",
    "atomic_torch_save",
    "load_checkpoint",
    "check_compatible",
    "capture_rng",
    "restore_rng",
    "replay_buffer_state",
    "load_replay_buffer_state",
]

CHECKPOINT_FORMAT = "tb3nav-checkpoint-v1"
#: ``format`` of a replay-buffer file (``replay_buffer-<env steps>.pt``), so that one given as a checkpoint is named.
BUFFER_FORMAT = "tb3nav-replay-buffer-v1"


class CheckpointError(UserError, ValueError):
    """A checkpoint that cannot be read, or that belongs to another run."""


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu",
                    formats: tuple[str, ...] = (CHECKPOINT_FORMAT,)) -> dict[str, Any]:
    """Read a checkpoint written by the loop (or another of our files whose ``format`` is in ``formats``); a missing,
    truncated or foreign file is a :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file; give the path of a last.pt or best.pt written by "
                              "tb3nav-train")
    try:
        # Our own files: they hold numpy/python RNG states and tensordicts, which weights_only refuses.
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as error:
        raise CheckpointError(f"checkpoint {path}: truncated or corrupt ({type(error).__name__}: "
                              f"{one_line(error)[:120]}); use another checkpoint, or delete it to start the run "
                              "afresh") from error
    found = state.get("format") if isinstance(state, dict) else type(state).__name__
    if found == BUFFER_FORMAT:
        raise CheckpointError(f"checkpoint {path}: a replay-buffer file, not a checkpoint; give the run's last.pt or "
                              "best.pt")
    if found not in formats:
        raise CheckpointError(f"checkpoint {path}: format {found!r} is not {' or '.join(map(repr, formats))}; give a "
                              "last.pt or best.pt written by tb3nav-train")
    return state


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                out.append(f"{name}: {a.get(key, '<absent>')!r} vs {b.get(key, '<absent>')!r}")
            else:
                out.extend(_diff(a[key], b[key], name))
        return out
    return [] if a == b else [f"{prefix}: {a!r} vs {b!r}"]


#: stands for "the schema has no such field" (None can be a default).
_NO_DEFAULT = object()


def _without_new_defaults(old: Mapping[str, Any], now: Mapping[str, Any], defaults: Mapping[str, Any],
                          prefix: str = "") -> tuple[dict, list[str]]:
    """``now`` without the keys that ``old`` lacks and that hold their schema default in ``now`` (fields added since
    ``old`` was written, set to what the older code did), and the dotted names of those keys."""
    kept, dropped = {}, []
    for key, value in now.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        default = defaults.get(key, _NO_DEFAULT)
        if key not in old:
            if default is not _NO_DEFAULT and value == default:
                dropped.append(name)
                continue
            kept[key] = value
        elif isinstance(value, Mapping) and isinstance(old[key], Mapping):
            kept[key], inner = _without_new_defaults(old[key], value, default if isinstance(default, Mapping) else {},
                                                     name)
            dropped.extend(inner)
        else:
            kept[key] = value
    return kept, dropped


def check_compatible(state: Mapping[str, Any], *, algo_name: str, config_hash: str, config: Mapping[str, Any],
                     path: str | os.PathLike, defaults: Mapping[str, Any] | None = None) -> list[str]:
    """Raise :class:`CheckpointError` when ``state`` was written by another algorithm or another config.

    ``defaults`` (:func:`tb3nav.platform.config.schema_defaults`): a field that the checkpoint's config lacks and that
    holds its schema default now was added to the code after the checkpoint was written, and stands for what that
    code did, so it does not block the resume (any other difference does). Returns the dotted names of such fields.
    """
    if state["algo_name"] != algo_name:
        raise CheckpointError(
            f"checkpoint {path}: written by algo {state['algo_name']!r}, this command runs algo {algo_name!r}; give "
            f"another run_dir, or algo={state['algo_name']}"
        )
    if state["config_hash"] == config_hash:
        return []
    from tb3nav.platform.config import HASH_EXCLUDED_KEYS
    from tb3nav.platform.config import config_hash as hash_of

    if defaults is not None:
        trimmed, added = _without_new_defaults(state["config"], dict(config), defaults)
        if added and hash_of(trimmed) == state["config_hash"]:
            return added
    differences = [
        line for line in _diff(state["config"], dict(config))
        if not any(line.startswith(key) for key in HASH_EXCLUDED_KEYS)
    ]
    raise CheckpointError(
        f"checkpoint {path}: written with another config (checkpoint vs now: {', '.join(differences[:10])}); give "
        "another run_dir, or the checkpoint's values"
    )


def capture_rng() -> dict[str, Any]:
    """The global RNG states: torch (CPU and CUDA), numpy's legacy global RNG and python's ``random``. The env's own
    generators are part of its ``checkpoint_state()``."""
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def replay_buffer_state(buffer: ReplayBuffer) -> dict[str, Any]:
    """What :func:`load_replay_buffer_state` needs to restore ``buffer`` exactly, through TorchRL's public API: the
    storage rows written so far, the write count, and the writer's and the sampler's own state dicts.

    Only the written rows are kept: ``LazyTensorStorage`` allocates its whole capacity at the first write, and
    ``ReplayBuffer.state_dict`` would save all of it (mostly zeros early in a run). Sampling uses the global torch
    RNG, which the checkpoint captures separately.
    """
    storage = buffer.storage
    rows = storage[:].clone() if len(storage) else None  # a clone: a view would save the whole capacity
    return {"rows": rows, "write_count": int(buffer.write_count), "writer": buffer.writer.state_dict(),
            "sampler": buffer.sampler.state_dict()}


def load_replay_buffer_state(buffer: ReplayBuffer, state: Mapping[str, Any]) -> None:
    """Restore :func:`replay_buffer_state` into ``buffer`` (a fresh buffer built like the saved one).

    The rows go back to their own places, written in the order that ends with the row written last, so the
    storage's last write position (which TorchRL's ``SliceSampler`` treats as a stream boundary in a full ring) is
    where it was.
    """
    expected = {"rows", "write_count", "writer", "sampler"}
    if not isinstance(state, Mapping) or set(state) != expected:
        found = sorted(state) if isinstance(state, Mapping) else type(state).__name__
        raise ValueError(f"a replay buffer state holds {sorted(expected)}; got {found}")
    buffer.empty()
    rows = state["rows"]
    if rows is not None:
        n = rows.shape[0]
        last = (int(state["write_count"]) - 1) % n  # the round-robin writer's last row
        order = (torch.arange(n) + last + 1) % n
        buffer.storage.set(order, rows[order])
    buffer.writer.load_state_dict(state["writer"])
    buffer.sampler.load_state_dict(state["sampler"])
