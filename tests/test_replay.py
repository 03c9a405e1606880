"""Replay: the reward-centred slice sampler (tb3nav.modules.replay) and the replay checkpoint state
(tb3nav.platform.checkpoint.replay_buffer_state / load_replay_buffer_state), both on TorchRL's public API."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, SliceSampler, TensorDictReplayBuffer

from tb3nav.modules.replay import RewardCentredSliceSampler
from tb3nav.platform.checkpoint import load_replay_buffer_state, replay_buffer_state

END = ("collector", "stream_end")


def _streams(n: int, steps: int, first: int = 0, rewards=()) -> TensorDict:
    """``[n, steps]``: observation = (global step, stream), reward 1 at the given (stream, step) pairs."""
    tick = torch.arange(first, first + steps, dtype=torch.float32).expand(n, steps)
    stream = torch.arange(n, dtype=torch.float32)[:, None].expand(n, steps)
    reward = torch.zeros(n, steps, 1)
    for r, t in rewards:
        reward[r, t] = 1.0
    flag = torch.zeros(n, steps, 1, dtype=torch.bool)
    return TensorDict({"observation": torch.stack([tick, stream], -1), ("next", "reward"): reward,
                       ("next", "done"): flag, ("next", "terminated"): flag.clone(),
                       ("next", "truncated"): flag.clone(), END: flag.clone()}, [n, steps])


def _sequence_buffer(capacity: int = 400, fraction: float = 0.5, slice_len: int = 5, slices: int = 8):
    sampler = RewardCentredSliceSampler(slice_len=slice_len, reward_fraction=fraction, end_key=END, traj_key=None,
                                        init_key=None, strict_length=True)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity, ndim=2), sampler=sampler, dim_extend=1,
                                  batch_size=slices * slice_len)


def test_rewarded_slices_hold_a_reward_are_contiguous_and_one_stream_each():
    torch.manual_seed(0)
    rb = _sequence_buffer()
    rb.extend(_streams(4, 30, rewards=[(2, 17)]))
    for _ in range(10):
        sample = rb.sample().reshape(-1, 5)
        tick, stream = sample["observation"][..., 0], sample["observation"][..., 1]
        assert (tick.diff(dim=-1) == 1).all() and (stream == stream[:, :1]).all()
        rewarded = sample["next", "reward"][..., 0] > 0
        assert rewarded[:4].any(dim=1).all() and (stream[:4, 0] == 2).all()  # the first half: around the reward
        assert not sample["next", "truncated"][:4].any()  # their stored flags
        assert sample["next", "truncated"][4:, -1].all()  # the uniform ones: SliceSampler's slice-end marks


def test_without_rewards_or_fraction_it_is_torchrl_slice_sampler():
    data = _streams(4, 30)
    reference = TensorDictReplayBuffer(
        storage=LazyTensorStorage(400, ndim=2), dim_extend=1, batch_size=40,
        sampler=SliceSampler(slice_len=5, end_key=END, traj_key=None, init_key=None, strict_length=True))
    reference.extend(data)
    for rb in (_sequence_buffer(), _sequence_buffer(fraction=0.0)):
        rb.extend(data)
        torch.manual_seed(1)
        a = rb.sample()
        torch.manual_seed(1)
        b = reference.sample()
        assert torch.equal(a["observation"], b["observation"])
    with pytest.raises(ValueError, match="reward_fraction"):
        _sequence_buffer(fraction=1.0)


def test_a_full_ring_never_gives_a_rewarded_slice_across_the_write_cursor():
    torch.manual_seed(2)
    rb = _sequence_buffer(capacity=4 * 20)  # 20 rows
    rb.extend(_streams(4, 14))
    rb.extend(_streams(4, 10, first=14, rewards=[(1, 3), (3, 9)]))  # wraps: rows 14..19 then 0..3, cursor at 4
    assert rb.sampler.next_row == 4
    for _ in range(20):
        tick = rb.sample().reshape(-1, 5)["observation"][:4, :, 0]
        assert (tick.diff(dim=-1) == 1).all()  # no slice mixes the newest rows with the oldest


@pytest.mark.parametrize("kind", ["transitions", "sequences_full_ring"])
def test_replay_state_keeps_only_written_rows_and_resumes_exactly(kind):
    if kind == "transitions":
        def make():
            return TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=RandomSampler(), batch_size=16)
        first, more = _streams(4, 10).reshape(-1), _streams(4, 3, first=10).reshape(-1)
    else:
        def make():
            return _sequence_buffer(capacity=4 * 20)
        first, more = _streams(4, 26, rewards=[(0, 5), (2, 24)]), _streams(4, 7, first=26, rewards=[(1, 2)])
    original = make()
    original.extend(first)
    state = replay_buffer_state(original)
    written = 40 if kind == "transitions" else 20
    assert state["rows"].shape[0] == written  # not the allocated capacity (1000 transitions)
    restored = make()
    load_replay_buffer_state(restored, state)
    assert len(restored) == len(original) and restored.write_count == original.write_count
    assert torch.equal(restored.storage[:]["observation"], original.storage[:]["observation"])
    for _ in range(2):  # same draws now, and after one more write each
        torch.manual_seed(3)
        a = original.sample()
        torch.manual_seed(3)
        b = restored.sample()
        assert torch.equal(a["observation"], b["observation"])
        original.extend(more)
        restored.extend(more)
    assert torch.equal(original.storage[:]["observation"], restored.storage[:]["observation"])


def test_a_foreign_replay_state_is_a_clear_error():
    with pytest.raises(ValueError, match="replay buffer state holds"):
        load_replay_buffer_state(_sequence_buffer(), {"_storage": {}})
