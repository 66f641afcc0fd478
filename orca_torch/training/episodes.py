"""Complete trajectories from a TorchRL collector, relabelled with a demo reward.

The collector yields complete episodes (``trajs_per_batch`` with the flat ``"cat"`` layout:
trajectories contiguous, delimited by ``("collector", "traj_ids")``). :class:`EpisodeRelabel`
is a replay-buffer transform: on ``extend`` (TorchRL calls ``inv``) it computes the reward
of every whole episode against the demos, writes it to ``("next", "reward")`` (the env's own
reward is kept as ``("next", "env_reward")``) and, for n-step agents, applies TorchRL's
``MultiStep`` per episode, so the buffer holds transitions ready for the loss.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data.postprocs import MultiStep
from torchrl.envs.transforms import Transform

__all__ = ["EpisodeRelabel", "split_episodes", "episode_states"]


def split_episodes(batch: TensorDictBase) -> list[TensorDictBase]:
    """Splits a flat batch of contiguous complete trajectories into one TensorDict each."""
    if batch.ndim != 1:
        batch = batch.reshape(-1)
    ids = batch.get(("collector", "traj_ids"), None)
    if ids is None:  # fall back on done flags
        done = batch.get(("next", "done")).reshape(-1)
        ends = (torch.nonzero(done).reshape(-1) + 1).tolist()
    else:
        ids = ids.reshape(-1)
        change = torch.nonzero(ids[1:] != ids[:-1]).reshape(-1) + 1
        ends = change.tolist() + [ids.numel()]
    out, start = [], 0
    for end in ends:
        if end > start:
            out.append(batch[start:end])
        start = end
    if start < batch.shape[0]:
        out.append(batch[start:])
    return out


def episode_states(episodes: list[TensorDictBase], key="observation") -> tuple[Tensor, Tensor]:
    """``(B, T+1, S)`` states (reset frame, then every next frame), zero-padded, and ``(B,)``
    the number of steps T of each episode."""
    lengths = torch.tensor([ep.shape[0] for ep in episodes])
    first = episodes[0].get(key)
    out = first.new_zeros(len(episodes), int(lengths.max()) + 1, first.shape[-1])
    for i, ep in enumerate(episodes):
        out[i, 0] = ep.get(key)[0]
        out[i, 1 : ep.shape[0] + 1] = ep.get(("next", key))
    return out, lengths


class EpisodeRelabel(Transform):
    """Replay-buffer transform writing a demo reward into every complete episode on extend.

    Args:
        reward_at: ``step -> reward callable``; the callable maps ``(features (B, T, F),
            lengths (B,))`` to rewards ``(B, T)`` (see
            :class:`orca_torch.training.relabel.DemoReward`).
        features: ``states (B, T+1, S) -> features (B, T+1, F)``; frame 0 is the reset frame
            (Metaworld's features measure the object's displacement from it).
        state_key: the state entry of the collected data.
        n_step: TorchRL ``MultiStep`` look-ahead (1: none) with discount ``gamma``.

    The loop sets :attr:`step` (env steps so far) so that a reward schedule can switch
    methods. ``last_rewards`` keeps the rewards of the latest extend for logging.
    """

    def __init__(self, reward_at: Callable[[int], Callable], features: Callable[[Tensor], Tensor],
                 *, state_key: str = "observation", n_step: int = 1, gamma: float = 0.9):
        super().__init__(in_keys=[], out_keys=[])
        self.reward_at = reward_at
        self.features = features
        self.state_key = state_key
        self.n_step = int(n_step)
        self.multistep = MultiStep(gamma=gamma, n_steps=self.n_step) if self.n_step > 1 else None
        self.step = 0
        self.last_rewards: Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # sampling: identity
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        episodes = split_episodes(tensordict)
        states, lengths = episode_states(episodes, self.state_key)
        feats = self.features(states)[:, 1:]  # (B, T, F): the frame after each step
        rewards = self.reward_at(self.step)(feats, lengths)  # (B, T)
        self.last_rewards = rewards
        out = []
        for i, ep in enumerate(episodes):
            ep = ep.clone(False)
            reward = ep.get(("next", "reward"))
            ep.set(("next", "env_reward"), reward)
            new = rewards[i, : ep.shape[0]].reshape(reward.shape).to(reward.dtype)
            ep.set(("next", "reward"), new)
            if self.multistep is not None:
                ep = self.multistep(ep[None])[0]
            out.append(ep.exclude("collector", "loc", "scale"))
        return torch.cat(out, 0)
