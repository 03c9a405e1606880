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

import os
import random
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torchrl.data import ReplayBuffer

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "atomic_torch_save",
    "load_checkpoint",
    "check_compatible",
    "capture_rng",
    "restore_rng",
    "env_generators",
    "replay_buffer_state",
    "load_replay_buffer_state",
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
