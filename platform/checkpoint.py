"""Checkpoints: atomic writes, RNG capture, and loud failures on a corrupt or mismatched file.

A checkpoint (``last.pt``, ``best.pt``) is one ``torch.save`` dict::

    format        CHECKPOINT_FORMAT
    algo_name     cfg.algo.name
    config_hash   tb3nav.platform.config.config_hash(resolved config)
    config        the resolved config (a plain dict)
    loop          the loop's counters (env steps, updates, episodes, pending statistics, best score, ...)
    algorithm     Algorithm.state_dict()
    rng           torch / cuda / numpy / python states and every torch.Generator of the env (see capture_rng)

Writes go to ``<name>.tmp`` then ``os.replace``, so a run killed mid-write leaves the previous checkpoint intact.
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

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "atomic_torch_save",
    "load_checkpoint",
    "check_compatible",
    "capture_rng",
    "restore_rng",
    "env_generators",
]

CHECKPOINT_FORMAT = "tb3nav-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, or that belongs to another run."""


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to ``path`` through a temporary file and ``os.replace`` (atomic on POSIX)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        torch.save(obj, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by the loop; a missing, truncated or foreign file is a :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        # Our own files: they hold numpy/python RNG states and replay tensordicts, which weights_only refuses.
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as error:
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupt or unreadable ({type(error).__name__}: {error})") from error
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"checkpoint {str(path)!r} has format {found!r}, expected {CHECKPOINT_FORMAT!r}")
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
            f"checkpoint {str(path)!r} was written by algo {state['algo_name']!r}, this run is algo {algo_name!r}; "
            "use another run_dir"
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
        f"checkpoint {str(path)!r} was written with another config (hash {state['config_hash']} vs "
        f"{config_hash}); differences (checkpoint vs now): {differences[:10]}; use another run_dir or the "
        "checkpoint's config"
    )


def env_generators(env: Any) -> dict[str, torch.Generator]:
    """Every ``torch.Generator`` held as an attribute of ``env`` or of the envs it wraps (TransformedEnv chains)."""
    from torchrl.envs import TransformedEnv

    found: dict[str, torch.Generator] = {}
    depth, current = 0, env
    while current is not None:
        for name, value in vars(current).items():
            if isinstance(value, torch.Generator):
                found[f"{depth}.{name}"] = value
        current = current.base_env if isinstance(current, TransformedEnv) else None
        depth += 1
    return found


def capture_rng(env: Any = None) -> dict[str, Any]:
    """RNG states of torch (CPU and CUDA), numpy's legacy global RNG, python's ``random`` and the env's generators."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "env": {name: gen.get_state() for name, gen in (env_generators(env) if env is not None else {}).items()},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: Mapping[str, Any], env: Any = None) -> None:
    """Inverse of :func:`capture_rng`; an env whose generators differ from the saved ones is a CheckpointError."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if env is not None:
        generators = env_generators(env)
        if set(generators) != set(state["env"]):
            raise CheckpointError(
                f"env random generators {sorted(generators)} differ from the checkpoint's {sorted(state['env'])}"
            )
        for name, gen in generators.items():
            gen.set_state(state["env"][name])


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
