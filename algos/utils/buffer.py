"""The replay buffer: transitions on the training device, sampled uniformly."""

import numpy as np
import torch


class ReplayBuffer:
    """Transitions (s, a, r, s', terminated) on the training device, sampled uniformly.

    Each transition is one row [s, a, r, s', terminated] of one tensor: adding it is one copy (on
    CUDA from pinned memory, without waiting for the GPU), sampling one gather.
    """

    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")

    def __init__(self, capacity, obs_dim, act_dim, device):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.widths = [obs_dim, act_dim, 1, obs_dim, 1]  # the FIELDS' columns
        self.data = torch.zeros(capacity, sum(self.widths), device=device)
        self.pinned = self.data.device.type == "cuda"

    def add(self, obs, action, reward, next_obs, terminated):
        row = torch.from_numpy(np.concatenate([obs, action, [reward], next_obs, [terminated]], dtype=np.float32))
        # a pinned copy per row: the caching host allocator reuses it only once the GPU has read it
        self.data[self.ptr].copy_(row.pin_memory() if self.pinned else row, non_blocking=True)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def fields(self, rows):
        """(obs, actions, rewards, next_obs, terminated) of rows (B, width): (B, S), (B, A), (B,), (B, S), (B,)."""
        obs, actions, rewards, next_obs, terminated = rows.split(self.widths, dim=-1)
        return obs, actions, rewards.squeeze(-1), next_obs, terminated.squeeze(-1)

    def state_dict(self):
        # the filled rows as one CPU copy: torch.save of a slice writes its whole storage (the capacity),
        # and a copy on the GPU would hold a second buffer there while it is saved; the fields are
        # views of that one copy, whose storage torch.save writes once
        filled = self.fields(self.data[: self.size].to("cpu", copy=True))
        return {"ptr": self.ptr, "size": self.size, **dict(zip(self.FIELDS, filled))}

    def load_state_dict(self, state):
        """The saved rows into this buffer; a larger one (a finished run continued to a larger total) keeps
        them in their order, oldest first, and fills on after them."""
        self.ptr, self.size = state["ptr"], state["size"]
        if self.size > self.capacity:
            raise ValueError(f"a checkpoint of {self.size} transitions does not fit a buffer of {self.capacity}")
        rows = torch.cat([state[key].reshape(self.size, -1) for key in self.FIELDS], dim=-1)
        if self.size < self.capacity and self.size and self.ptr < self.size:  # saved full at a smaller capacity
            rows = torch.cat([rows[self.ptr:], rows[: self.ptr]])  # unrolled: oldest first (ptr 0: as it was)
            self.ptr = self.size
        self.data[: self.size] = rows.to(self.data.device)

    def sample(self, batch_size):
        idx = torch.randint(self.size, (batch_size,), device=self.data.device)
        return self.fields(self.data[idx])
