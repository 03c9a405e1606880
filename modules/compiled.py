"""``torch.compile`` of a loss computation with an on-disk cache and a one-warning fallback to eager.

The model-free updates spend about half their CPU time outside the matrix products, in the Python of TorchRL's
losses (tensordict bookkeeping, functional calls over the stacked critics, distributions); DreamerV3's small
networks spend most of theirs dispatching elementwise ops (RMSNorm, SiLU, categoricals, two-hot and lambda-return
arithmetic). Compiling a loss's forward (its backward comes compiled with it, through AOTAutograd) removes most of
that. The optimiser steps and the target update stay eager: they are fused or foreach kernels already.

Inductor keeps its FX-graph and AOTAutograd caches on disk, in ``TORCHINDUCTOR_CACHE_DIR`` (torch's default:
``/tmp/torchinductor_<user>``; importing torchrl fixes it, so set it before Python starts to move it), and a later
run with the same shapes and thread count skips code generation.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch

__all__ = ["INDUCTOR_OPTIONS", "compiled_or_eager"]

#: ``fallback_random``: random ops draw from ATen's generator as in eager, so a seeded compiled run samples the
#: same actions and noise as an eager one (the same-math test and exact resume rely on it).
INDUCTOR_OPTIONS = {"fallback_random": True}


def compiled_or_eager(fn: Callable, what: str, backend: str | Callable = "inductor") -> Callable:
    """``torch.compile(fn)``. If compiling fails (no C++ compiler, an unsupported construct), warn once naming
    ``what`` and run ``fn`` eagerly from then on; the failed call is re-run eagerly, which is safe because ``fn``
    (a loss forward) changes no state before it returns."""
    options = INDUCTOR_OPTIONS if backend == "inductor" else None
    current = [torch.compile(fn, backend=backend, options=options)]

    def call(*args, **kwargs):
        if current[0] is not fn:
            try:
                return current[0](*args, **kwargs)
            except Exception as error:  # noqa: BLE001  any compiler failure: the eager function is always right
                warnings.warn(f"torch.compile of {what} failed ({type(error).__name__}: {str(error)[:200]}); "
                              "running it eagerly", RuntimeWarning, stacklevel=2)
                current[0] = fn
        return fn(*args, **kwargs)

    return call
