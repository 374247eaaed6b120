"""Fuzzing LCBT.load_state_dict with corrupted real states: no crash, no hang, no partial load.

Each example takes a real state (trees with expansions, statistics in several cells, on both
engines, both ``counts`` and with ``step_bucket`` 1 and 2), corrupts it (a value, a shape, a dtype, a dropped or unknown key, two
entries swapped, a cycle, an out-of-range index), and loads it. A load either succeeds (the corruption
happened to give a valid state, and the LCBT then selects and updates normally) or raises
``ValueError``; after a refused load the state and the next decisions are those of a twin that never
saw it. A hang is caught by an alarm; a crash of the compiled engine would end the test process.

The number of examples per engine is ``LCBT_FUZZ_EXAMPLES`` (default 40: a few seconds); a longer
local run: ``LCBT_FUZZ_EXAMPLES=5000 python -m pytest tests/test_lcbt_state_fuzz.py``.
"""

from __future__ import annotations

import functools
import math
import os
import signal

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchrl_lcbt import LCBT
from torchrl_lcbt.algorithm import numba_available

EXAMPLES = int(os.environ.get("LCBT_FUZZ_EXAMPLES", "40"))
SETTINGS = dict(
    low=[-1.0, -2.0], high=[1.0, 2.0], horizon=3, num_cells=5, nu1=6.0, rho=0.6, cell_diameter=0.0
)
# (engine, counts, step_bucket): with step_bucket=2 the H = 3 steps share 2 trees.
ENGINES = [
    ("python", "cell", 1),
    ("python", "node", 1),
    ("python", "cell", 2),
    ("python", "node", 2),
    pytest.param(
        "compiled",
        "cell",
        1,
        marks=pytest.mark.skipif(not numba_available(), reason="the compiled engine needs numba"),
    ),
]
QUERIES = (torch.tensor([0, 1, 2, 0, 1, 2]), torch.tensor([0, 1, 2, 3, 4, 4]))
INTEGER_KEYS = (
    "tree_sizes",
    "tree_depth",
    "tree_index",
    "tree_left",
    "stats_sizes",
    "stats_cell",
    "stats_node",
    "stats_count",
    "node_counts",
)


def build(engine: str, counts: str, step_bucket: int = 1) -> LCBT:
    return LCBT(**SETTINGS, engine=engine, counts=counts, step_bucket=step_bucket)


def play(lcbt: LCBT, episodes: int, seed: int) -> None:
    """Episodes chosen by ``lcbt``'s own walks (its trees expand), rewards from a seeded stream."""
    generator = torch.Generator().manual_seed(seed)
    for _ in range(episodes):
        length = int(torch.randint(1, lcbt.horizon + 1, (1,), generator=generator))
        cells = torch.randint(lcbt.num_cells, (length,), generator=generator)
        node, _ = lcbt.select(torch.arange(length), cells)
        attacked = torch.rand(length, generator=generator) < 0.8
        reward = torch.rand(length, generator=generator, dtype=torch.float64)
        lcbt.update_episode(cells, node, reward, attacked)


@functools.cache
def real_state(engine: str, counts: str, step_bucket: int = 1) -> dict[str, torch.Tensor]:
    lcbt = build(engine, counts, step_bucket)
    play(lcbt, episodes=60, seed=0)
    state = lcbt.state_dict()
    assert max(state["tree_sizes"].tolist()) > 5 and state["stats_sizes"].sum() > 10
    assert state["tree_sizes"].shape == (lcbt.num_trees,)
    return state


def loaded(engine: str, counts: str, step_bucket: int = 1) -> LCBT:
    lcbt = build(engine, counts, step_bucket)
    lcbt.load_state_dict(real_state(engine, counts, step_bucket))
    return lcbt


def same_state(first: dict, second: dict) -> bool:
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang


@st.composite
def corruptions(draw, state: dict[str, torch.Tensor]):
    """A corrupted copy of ``state`` and a description of what was done."""
    state = {key: value.clone() for key, value in state.items()}
    keys = sorted(state)
    kind = draw(
        st.sampled_from(
            ["value", "shape", "dtype", "drop", "swap", "cycle", "range", "unknown", "type"]
        )
    )
    key = draw(st.sampled_from([k for k in keys if k != "generator_state"]))
    value = state[key]
    flat = value.reshape(-1)
    if kind == "value" and flat.numel():
        position = draw(st.integers(0, flat.numel() - 1))
        if value.is_floating_point():
            flat[position] = draw(
                st.floats(allow_nan=True, allow_infinity=True, width=64)
                | st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e308])
            )
        else:
            flat[position] = draw(
                st.integers(-3, 12) | st.integers(-(2**62), 2**62) | st.sampled_from([-1, 2**31])
            )
    elif kind == "shape":
        cut = draw(st.integers(-3, 3))
        if cut < 0:
            state[key] = value[:cut] if value.ndim else value.reshape(1)
        elif cut > 0:
            state[key] = torch.cat([value.reshape(-1, *value.shape[1:])] * 2)[: value.numel() + cut]
        else:
            state[key] = value.unsqueeze(0)
    elif kind == "dtype":
        state[key] = value.to(
            draw(
                st.sampled_from([torch.int32, torch.float32, torch.float64, torch.bool, torch.long])
            )
        )
    elif kind == "drop":
        del state[key]
    elif kind == "swap":
        other = draw(st.sampled_from([k for k in keys if k != key]))
        state[key], state[other] = state[other], state[key]
    elif kind == "cycle":
        # A node's left child pointed at itself, an ancestor (the root) or the other tree's node.
        left = state["tree_left"]
        internal = (left >= 0).nonzero().squeeze(-1).tolist()
        node = draw(st.sampled_from(internal))
        starts = (torch.cumsum(state["tree_sizes"], 0) - state["tree_sizes"]).tolist()
        local = node - max(start for start in starts if start <= node)
        left[node] = draw(st.sampled_from([local, 0, max(local - 1, 0), 1]))
    elif kind == "range":
        target = draw(st.sampled_from(["stats_node", "stats_cell", "tree_left", "stats_count"]))
        column = state[target]
        position = draw(st.integers(0, column.numel() - 1))
        column[position] = draw(st.sampled_from([-2, 10**6, 2**40, -(2**40), 64, 5]))
    elif kind == "unknown":
        state[draw(st.sampled_from(["weights", "tree_parent", "shapes"]))] = torch.zeros(3)
    elif kind == "type":
        state[key] = draw(st.sampled_from([value.tolist(), value.numpy(), None, "x"]))
    return kind, key, state


@pytest.mark.parametrize(("engine", "counts", "step_bucket"), ENGINES)
def test_lcbt_state_fuzz_corrupted_states_are_refused_whole(engine, counts, step_bucket):
    """A corrupted state loads (if valid) or raises ValueError leaving state and decisions unchanged."""
    base = real_state(engine, counts, step_bucket)
    outcomes = {"refused": 0, "loaded": 0}

    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(data=st.data())
    def check(data):
        kind, key, state = data.draw(corruptions(base))
        lcbt, twin = (loaded(engine, counts, step_bucket) for _ in range(2))
        before = lcbt.state_dict()
        previous = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(20)
        try:
            lcbt.load_state_dict(state)
        except ValueError:
            outcomes["refused"] += 1
            assert same_state(lcbt.state_dict(), before), (kind, key)
            # The next decisions and the next update are the twin's.
            for first, second in zip(lcbt.select(*QUERIES), twin.select(*QUERIES)):
                assert torch.equal(first, second), (kind, key)
            play(lcbt, episodes=3, seed=1)
            play(twin, episodes=3, seed=1)
            assert same_state(lcbt.state_dict(), twin.state_dict()), (kind, key)
        except _Hang:
            pytest.fail(f"load_state_dict hung on a {kind} corruption of {key!r}")
        else:
            outcomes["loaded"] += 1  # a valid state: the LCBT works from it
            play(lcbt, episodes=3, seed=1)
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, previous)

    check()
    print(f"{engine}/{counts}/{step_bucket}: {outcomes}")
    assert outcomes["refused"] > outcomes["loaded"]


@pytest.mark.parametrize(("engine", "counts", "step_bucket"), ENGINES)
def test_lcbt_state_fuzz_cycles_and_foreign_boxes_are_refused(engine, counts, step_bucket):
    """The issue's cases: a cycle in tree_left, a state over another action box, a short entry;
    and a state of another step_bucket, or without the entry where step_bucket is not 1."""
    state = real_state(engine, counts, step_bucket)
    lcbt = loaded(engine, counts, step_bucket)
    before = lcbt.state_dict()
    cyclic = dict(state, tree_left=state["tree_left"].clone())
    internal = int((cyclic["tree_left"] > 0).nonzero()[1])
    cyclic["tree_left"][internal] = 0
    with pytest.raises(ValueError, match="'tree_left'"):
        lcbt.load_state_dict(cyclic)
    other = build(engine, counts, step_bucket)
    other.__init__(
        **{**SETTINGS, "low": [-2.0, -2.0]}, engine=engine, counts=counts, step_bucket=step_bucket
    )
    with pytest.raises(ValueError, match="another action box"):
        lcbt.load_state_dict(other.state_dict())
    with pytest.raises(ValueError, match="'stats_mean': expected shape"):
        lcbt.load_state_dict(dict(state, stats_mean=state["stats_mean"][:-1]))
    with pytest.raises(ValueError, match="'stats_node'"):
        lcbt.load_state_dict(dict(state, stats_node=state["stats_node"] + 10**6))
    foreign = real_state("python", counts, 3 - step_bucket)  # the other step_bucket's state
    with pytest.raises(ValueError, match="'step_bucket': the state is from an LCBT with"):
        lcbt.load_state_dict(foreign)
    with pytest.raises(ValueError, match="'tree_sizes': the state has"):
        lcbt.load_state_dict(dict(foreign, step_bucket=state["step_bucket"]))
    unmarked = {key: value for key, value in state.items() if key != "step_bucket"}
    if step_bucket == 1:  # a state saved before the option existed
        lcbt.load_state_dict(unmarked)
    else:
        with pytest.raises(ValueError, match="it has no step_bucket entry"):
            lcbt.load_state_dict(unmarked)
    assert same_state(lcbt.state_dict(), before)
