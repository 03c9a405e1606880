"""The env's behaviour is pinned by rollouts recorded before the envs/ rewrite (tests/golden_rollouts.py): rewards
and flags identical, observations and poses within 1e-6."""

from __future__ import annotations

import numpy as np
import pytest

from golden_rollouts import CASES, FLAG_KEYS, GOLDEN_PATH, case_name, rollout


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN_PATH) as data:
        return dict(data)


@pytest.mark.parametrize("case", CASES, ids=[case_name(*c) for c in CASES])
def test_rollout_matches_golden(golden, case):
    name = case_name(*case)
    now = rollout(*case)
    for key in ("reward", *FLAG_KEYS):
        np.testing.assert_array_equal(now[key], golden[f"{name}/{key}"], err_msg=f"{name}/{key}")
    for key in ("observation", "next_observation", "poses"):
        np.testing.assert_allclose(now[key], golden[f"{name}/{key}"], rtol=0, atol=1e-6, err_msg=f"{name}/{key}")
