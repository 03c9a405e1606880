"""A TorchRL ``SliceSampler`` that draws part of each batch around stored positive rewards.

DreamerV3 (Hafner et al. 2023, arXiv:2301.04104) replays uniform ``seq_len`` slices. In a sparse-reward task (the
navigation task's only positive reward is the goal bonus) early batches then rarely hold a reward, the reward head
learns to predict ~0 and imagination carries no goal signal. :class:`RewardCentredSliceSampler` replaces a share of
the uniform slices by slices that hold a stored positive reward at a uniformly random place. Like prioritised replay
(Schaul et al. 2016) this biases what the world model sees; ``reward_fraction=0`` is TorchRL's ``SliceSampler``.

It subclasses the public ``Sampler`` extension point: the write cursor comes from the ``extend`` / ``add`` hooks,
the rewards from the storage's public indexing, and the cursor is part of the sampler's ``state_dict``.

Example:
    >>> sampler = RewardCentredSliceSampler(slice_len=64, reward_fraction=0.25, end_key=("collector", "stream_end"),
    ...                                     traj_key=None, init_key=None, strict_length=True)
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(500_000, ndim=2), sampler=sampler, dim_extend=1,
    ...                             batch_size=16 * 64)
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.data import SliceSampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["RewardCentredSliceSampler"]


class RewardCentredSliceSampler(SliceSampler):
    """``SliceSampler`` over a ``[time rows, streams]`` storage (``LazyTensorStorage(ndim=2)`` written with
    ``dim_extend=1``) whose first ``max(1, int(reward_fraction * slices))`` slices each hold a stored transition with
    a positive ``reward_key``, one stream's contiguous steps, never across the write cursor of a full ring.

    Those slices carry their stored ``done`` / ``terminated`` / ``truncated`` flags; the uniform slices carry the
    flags ``SliceSampler`` writes. Without a stored positive reward (or one that fits) the batch is all uniform.

    Args:
        slice_len: steps per slice (the other ``SliceSampler`` arguments pass through).
        reward_fraction: share of the slices drawn around positive rewards, in ``[0, 1)``.
        reward_key: the stored reward entry.
    """

    def __init__(self, *, slice_len: int, reward_fraction: float = 0.0,
                 reward_key: NestedKey = ("next", "reward"), **kwargs):
        super().__init__(slice_len=slice_len, **kwargs)
        if not 0.0 <= reward_fraction < 1.0:
            raise ValueError(f"reward_fraction must be in [0, 1), got {reward_fraction}")
        self.reward_fraction, self.reward_key = float(reward_fraction), reward_key
        self.next_row = 0  # the row the next write goes to: in a full ring, the oldest one

    def _track(self, index: torch.Tensor) -> None:
        # index: the written coordinates ([..., storage ndim]) in write order; the last one's row was written last.
        rows = index[..., 0] if index.ndim > 1 else index
        if rows.numel():
            self.next_row = int(rows.reshape(-1)[-1]) + 1

    def extend(self, index: torch.Tensor) -> None:
        super().extend(index)
        self._track(index)

    def add(self, index: torch.Tensor) -> None:
        super().add(index)
        self._track(torch.as_tensor(index))

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "next_row": self.next_row}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self.next_row = int(state_dict.get("next_row", 0))

    def sample(self, storage: Storage, batch_size: int) -> tuple[tuple[torch.Tensor, ...], dict]:
        index, info = super().sample(storage, batch_size)
        if self.reward_fraction <= 0:
            return index, info
        rewarded = self._rewarded_index(storage, max(1, int(self.reward_fraction * (batch_size // self.slice_len))))
        if rewarded is None:
            return index, info
        n = rewarded[0].numel()
        stored = storage[rewarded]
        index = tuple(torch.cat([mine, theirs[n:]]) for mine, theirs in zip(rewarded, index))
        info = {key: torch.cat([stored.get(key), value[n:]]) for key, value in info.items()}
        return index, info

    def _rewarded_index(self, storage: Storage, count: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(rows, streams) of ``count`` slices around random positive rewards (flat, slice after slice), or None."""
        t = self.slice_len
        if len(storage) == 0:
            return None
        reward = storage[:].get(self.reward_key)[..., 0]  # [rows written, streams]
        filled, streams = reward.shape
        if filled < t:
            return None
        times, owners = (reward > 0).nonzero(as_tuple=True)
        if times.numel() == 0:
            return None
        pick = torch.randint(times.numel(), (count,))
        start = (times[pick] - torch.randint(t, (count,))).clamp(0, filled - t)
        capacity_rows = -(storage.max_size // -streams)  # how TorchRL's round-robin writer wraps
        if filled == capacity_rows:  # a full ring: a slice must not run across the write cursor (old | new data)
            cursor = self.next_row % filled
            ok = ~((start < cursor) & (start + t > cursor))
            start, pick = start[ok], pick[ok]
            if start.numel() == 0:
                return None
        steps = start[:, None] + torch.arange(t)
        return steps.reshape(-1), owners[pick][:, None].expand_as(steps).reshape(-1)
