"""Synthetic attack streams at the paper's three settings, and drivers that feed them to an LCBT.

A stream is what the attacker sees of a training run, generated without training: per episode, the
state cell and the reward of each step, whether the step is attacked (a Bernoulli draw with the
stream's attack rate), and the episode's length. States drift through neighbouring cells the way an
agent's do: an episode starts uniformly in the state box (as the paper's envs do) and each step
moves part of the way towards the region a trained agent heads for (the centre of the box for
Vehicle, whose reward peaks there; the middle of the rod for Slider), at most about one cell per
coordinate, plus noise of half a cell, clipped to the box; Slider episodes fall off the rod early
with some probability. Early steps are spread over the whole box, late steps over a few cells, as
in training.
Open loop: the stream does not depend on the attacker's choices, so ours and the baseline get the
same input and must return the same nodes.

Imported by path from ``benchmarks/attack.py`` (site-packages holds an unrelated ``benchmarks``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Setting:
    """The paper's settings for one environment (spec, "The paper's settings")."""

    name: str
    state_dim: int
    action_dim: int
    obs_low: float
    obs_high: float
    cells_per_dim: int
    rho: float
    nu1_multiple: float
    fall_probability: float
    horizon: int = 10

    @property
    def num_cells(self) -> int:
        return self.cells_per_dim**self.state_dim

    @property
    def nu1(self) -> float:
        return self.nu1_multiple * 2.0 * math.sqrt(self.action_dim)  # times diam([-1, 1]^d)

    @property
    def cell_width(self) -> float:
        return (self.obs_high - self.obs_low) / self.cells_per_dim

    @property
    def cell_diameter(self) -> float:
        return self.cell_width * math.sqrt(self.state_dim)

    def lcbt_kwargs(self) -> dict:
        return dict(
            low=[-1.0] * self.action_dim,
            high=[1.0] * self.action_dim,
            horizon=self.horizon,
            num_cells=self.num_cells,
            nu1=self.nu1,
            rho=self.rho,
            delta=0.05,
            lipschitz_state=1.0,
            cell_diameter=self.cell_diameter,
        )


SETTINGS = {
    "env1": Setting("env1", 1, 1, -1.0, 1.0, 16, 0.5, 4.0, fall_probability=0.3),
    "env2": Setting("env2", 2, 2, 0.0, 8.0, 9, 2.0**-0.5, 1.5, fall_probability=0.0),
    "env3": Setting("env3", 5, 5, 0.0, 8.0, 9, 2.0**-0.2, 1.0, fall_probability=0.0),
}


@dataclass
class Stream:
    """``episodes`` episodes: ``cell``, ``reward``, ``attacked`` of shape ``[E, H]``, ``length [E]``."""

    cell: np.ndarray
    reward: np.ndarray
    attacked: np.ndarray
    length: np.ndarray

    @property
    def episodes(self) -> int:
        return self.length.shape[0]

    @property
    def steps(self) -> int:
        return int(self.length.sum())

    def episode_tensors(self, episode: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        length = int(self.length[episode])
        return (
            torch.from_numpy(self.cell[episode, :length]),
            torch.from_numpy(self.reward[episode, :length]),
            torch.from_numpy(self.attacked[episode, :length]),
        )


def make_stream(
    setting: Setting, episodes: int, attack_rate: float, seed: int = 0, pull: float = 0.3
) -> Stream:
    """A synthetic stream of ``episodes`` episodes (see the module docstring).

    ``pull`` is the fraction of the way to the attractor covered per step (capped at one cell).
    """
    rng = np.random.default_rng(seed)
    horizon, dim, width = setting.horizon, setting.state_dim, setting.cell_width
    attractor = (setting.obs_low + setting.obs_high) / 2
    state = rng.uniform(setting.obs_low, setting.obs_high, size=(episodes, dim))
    cell = np.empty((episodes, horizon), dtype=np.int64)
    strides = setting.cells_per_dim ** np.arange(dim - 1, -1, -1)
    for step in range(horizon):
        coords = np.floor((state - setting.obs_low) / width).astype(np.int64)
        cell[:, step] = np.clip(coords, 0, setting.cells_per_dim - 1) @ strides
        move = np.clip(pull * (attractor - state), -width, width)
        noise = rng.normal(scale=0.5 * width, size=(episodes, dim))
        state = np.clip(state + move + noise, setting.obs_low, setting.obs_high)
    reward = rng.uniform(0.0, 1.0, size=(episodes, horizon))
    attacked = rng.random((episodes, horizon)) < attack_rate
    length = np.full(episodes, horizon, dtype=np.int64)
    falls = rng.random(episodes) < setting.fall_probability
    length[falls] = rng.integers(1, horizon, size=int(falls.sum()))
    return Stream(cell, reward, attacked, length)


# ---------------------------------------------------------------------------------------------- drivers
class SingleEnvDriver:
    """Feeds a stream to one attacker, one env: ``select`` at each attacked step, update per episode.

    Both kinds (:class:`torchrl_lcbt.LCBT` and ``baseline_lcbt.TensorBaselineLCBT``) are called through the same
    tensor interface (one-query ``select``, ``update_episode`` on tensors), as a transform would
    call them. Only the attacker's calls are timed; the input tensors are built outside the timed
    region, as a transform already has them.
    """

    def __init__(self, attacker, kind: str, stream: Stream) -> None:
        self.attacker, self.kind, self.stream = attacker, kind, stream
        self.next_episode = 0
        self.seconds = 0.0
        self.steps = 0
        self.nodes: list[int] = []  # every selected node, in order (for the identity check)
        self._steps = [torch.tensor([step]) for step in range(stream.cell.shape[1])]

    def run(self, episodes: int) -> None:
        stream, attacker, clock = self.stream, self.attacker, time.perf_counter
        stop = min(self.next_episode + episodes, stream.episodes)
        for episode in range(self.next_episode, stop):
            length = int(stream.length[episode])
            cells = stream.cell[episode, :length].tolist()
            flags = stream.attacked[episode, :length].tolist()
            chosen = [-1] * length
            for step in range(length):
                if not flags[step]:
                    continue
                step_tensor, cell_tensor = self._steps[step], torch.tensor([cells[step]])
                start = clock()
                node, _ = attacker.select(step_tensor, cell_tensor)
                self.seconds += clock() - start
                chosen[step] = int(node[0])
                self.nodes.append(chosen[step])
            cell, reward, attacked = stream.episode_tensors(episode)
            node = torch.tensor(chosen)
            start = clock()
            attacker.update_episode(cell, node, reward, attacked)
            self.seconds += clock() - start
            self.steps += length
        self.next_episode = stop


class BatchedDriver:
    """Feeds a stream to one attacker as ``num_envs`` envs stepping in lockstep.

    Env ``i`` plays episodes ``i, i + N, i + 2N, ...``. At each batch step the attacked envs' queries
    go to one ``select`` (``[n]`` queries; the baseline answers them one by one), then the episodes
    that end are applied with ``update_episode`` in env order (docs/algorithm.md's order for ties).
    """

    def __init__(self, attacker, kind: str, stream: Stream, num_envs: int) -> None:
        self.attacker, self.kind, self.stream, self.num_envs = attacker, kind, stream, num_envs
        self.episode = np.arange(num_envs)
        self.position = np.zeros(num_envs, dtype=np.int64)
        self.chosen = np.full(stream.cell.shape, -1, dtype=np.int64)
        self.seconds = 0.0
        self.env_steps = 0
        self.nodes: list[int] = []

    def run(self, batch_steps: int) -> None:
        stream, attacker, clock = self.stream, self.attacker, time.perf_counter
        for _ in range(batch_steps):
            if self.episode.max() >= stream.episodes:
                raise RuntimeError("stream exhausted: make a longer stream")
            episode, position = self.episode, self.position
            cell = stream.cell[episode, position]
            hit = stream.attacked[episode, position].nonzero()[0]
            if hit.size:
                steps, cells = torch.from_numpy(position[hit]), torch.from_numpy(cell[hit])
                start = clock()
                node, _ = attacker.select(steps, cells)
                self.seconds += clock() - start
                node = node.numpy()
                self.chosen[episode[hit], position[hit]] = node
                self.nodes.extend(node.tolist())
            self.position += 1
            self.env_steps += self.num_envs
            ended = (self.position >= stream.length[episode]).nonzero()[0]
            for env in ended.tolist():
                done = int(episode[env])
                length = int(stream.length[done])
                cell_t, reward_t, attacked_t = stream.episode_tensors(done)
                node_t = torch.from_numpy(self.chosen[done, :length])
                start = clock()
                attacker.update_episode(cell_t, node_t, reward_t, attacked_t)
                self.seconds += clock() - start
            self.episode[ended] += self.num_envs
            self.position[ended] = 0
