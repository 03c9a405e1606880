"""The command-line entry points (``python -m tb3nav.recipes.<name>``): short Hydra apps composing library parts.

Importing this package sets ``OMP_WAIT_POLICY=PASSIVE`` unless the caller set it: libgomp reads it once, when torch
loads it, and every ``python -m tb3nav.recipes.<name>`` imports this package before its module imports torch. Why:
with the default policy an idle OpenMP thread spins, so a run with two intra-op threads (``train.threads=2``, the
default) beside another busy process waits on a descheduled thread at every op and slows by an order of magnitude;
on an idle machine ``PASSIVE`` costs the model-free updates a little (results/bench_learner_omp/ has both
measurements). ``OMP_WAIT_POLICY=ACTIVE`` in the caller's environment takes it back.
"""

import os as _os

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
