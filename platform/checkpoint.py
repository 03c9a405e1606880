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

import copy
import os
import random
from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from tensordict import TensorDictBase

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
]

CHECKPOINT_FORMAT = "tb3nav-checkpoint-v1"
#: ``format`` of a replay-buffer file (``replay_buffer-<env steps>.pt``), so that one given as a checkpoint is named.
BUFFER_FORMAT = "tb3nav-replay-buffer-v1"


class CheckpointError(UserError, ValueError):
    """A checkpoint that cannot be read, or that belongs to another run."""


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by the loop; a missing, truncated or foreign file is a :class:`CheckpointError`."""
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
    if found != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path}: format {found!r} is not {CHECKPOINT_FORMAT!r}; give a last.pt or "
                              "best.pt written by tb3nav-train")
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


def compact_buffer_state(state: dict) -> dict:
    """A replay buffer's ``state_dict()`` with its storage cut to the rows written so far.

    TorchRL's ``LazyTensorStorage`` allocates its whole capacity at the first write and its ``state_dict`` holds all
    of it (a 200k-transition DreamerV3 buffer at 360 beams is ~0.6 GB of mostly zeros after 20k env steps). Rows past
    the writer's count were never written, so dropping them loses nothing; :func:`expand_buffer_state` restores the
    shape before ``load_state_dict``.
    """
    storage = state.get("_storage", {})
    data, writer = storage.get("_storage"), state.get("_writer", {})
    if data is None or "_write_count" not in writer:
        return state
    capacity = _leading(data)
    rows = min(int(writer["_write_count"]), capacity)
    out = dict(state)
    kept = _map_tensors(data, lambda t: t[:rows].clone())
    out["_storage"] = {**storage, "_storage": kept, "_capacity_rows": capacity}
    return out


def expand_buffer_state(state: dict) -> dict:
    """Undo :func:`compact_buffer_state` (zero rows appended up to the saved capacity); other states pass through."""
    storage = state.get("_storage", {})
    if "_capacity_rows" not in storage:
        return state
    capacity = int(storage["_capacity_rows"])

    def pad(t):
        if t.shape[0] >= capacity:
            return t
        zeros = torch.zeros_like(t[:1]).expand(capacity - t.shape[0], *t.shape[1:])
        return torch.cat([t, zeros.clone()], 0)

    out = dict(state)
    out["_storage"] = {k: v for k, v in storage.items() if k != "_capacity_rows"}
    out["_storage"]["_storage"] = _map_tensors(storage["_storage"], pad)
    return out


def _leading(data) -> int:
    if isinstance(data, (torch.Tensor, TensorDictBase)):
        return int(data.shape[0])
    return _leading(next(iter(data.values())))


def _map_tensors(data, fn):
    """``fn`` on every tensor (a TensorDict as a whole: its batch size is what the storage indexes)."""
    if isinstance(data, (torch.Tensor, TensorDictBase)):
        return fn(data)
    out = OrderedDict((k, _map_tensors(v, fn)) for k, v in data.items())
    metadata = getattr(data, "_metadata", None)  # a TensorDict state dict keeps its batch sizes there
    if metadata is not None:
        out._metadata = copy.deepcopy(metadata)
    return out
