"""The command-line entry points (``python -m tb3nav.recipes.<name>``): short Hydra apps composing library parts.

Importing this package sets ``OMP_WAIT_POLICY=PASSIVE`` unless the caller set it: libgomp reads it once, when torch
loads it, and every ``python -m tb3nav.recipes.<name>`` imports this package before its module imports torch. Why:
with the default policy an idle OpenMP thread spins, and a run with two intra-op threads (``train.threads=2``, the
default) beside another busy process waits on a descheduled thread at every op. Measured on the 2-core machines
(2026-12-18, a TD3-sized 400-300 MLP update at batch 128): beside a DreamerV3 run at ``nice 10``, 6 updates/s with two
threads and the default policy, 284 with ``PASSIVE``, 304 with one thread; alone, 443-459 with the default, 397-414
with ``PASSIVE``. The default ``make train`` itself slowed from 86-92 to 2.4 learner updates/s beside that run
(56-60 with ``PASSIVE``). On an idle machine ``PASSIVE`` costs the model-free updates 2-24 % against ``ACTIVE``
(results/bench_learner_omp/); ``OMP_WAIT_POLICY=ACTIVE`` in the caller's environment takes it back.
"""

import os as _os

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
