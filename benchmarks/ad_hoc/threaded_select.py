"""Would threads in LCBT's select kernel pay at N = 4096? (one-off diagnostic, not used by the attack)

``python benchmarks/ad_hoc/threaded_select.py [--envs 4096] [--batches 20] [--threads 2]``: runs a
TorchRL ``Collector`` with a random policy on the native batched vehicle5d env attacked by
``make_attack("vehicle5d", "lcbt")`` (the compiled engine), keeps the queries of the last batch
step and the attack's state, then times on that state, interleaved, the select kernel as built
(``kernels.select``: one thread, read-ahead in blocks) against a variant with ``parallel=True``:
the distinct ``(step, cell)`` pairs found first (as the kernel's memo does), then walked in
blocks spread over threads (``prange``), each thread with its own scratch arrays and the walks
with their own stamps. It checks that both give the same nodes, and measures wall and process CPU
time per call, the caches flushed before each (a 64 MB write: in a collector, the env's step and
the rest of the batch step run between two selects). Then it forks, and runs the threaded kernel
in the child (fork safety of the threading layer once its threads have started). Last, on the same
state and queries, what a direct head array would save: the queries' list heads read through the
hash table (as the kernel reads them) against the same heads from an array of ``H M`` entries.

Run with ``NUMBA_THREADING_LAYER=workqueue|omp|tbb`` to pick the layer (tbb needs ``pip install
tbb``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numba
import numpy as np
from numba import njit, prange
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import RandomPolicy

from torchrl_lcbt import envs
from torchrl_lcbt.algorithm.compiled import kernels
from torchrl_lcbt.algorithm.compiled.lcbt import CompiledLCBT

BLOCK = kernels.PREFETCH


@njit(parallel=True, nogil=True)
def select_threaded(steps, cells, nodes, horizon, num_cells, delta, state_term, sizes, tree,
                    meta, table, slots, mean, scratch_int, scratch_float, counters):  # fmt: skip
    """The nodes of ``kernels.select`` (no actions written), the distinct pairs walked in threads."""
    queries = steps.shape[0]
    root = kernels.log_root(counters, num_cells, delta)
    capacity = 1
    while capacity < 2 * queries:
        capacity *= 2
    memo = np.full((capacity, 2), kernels.EMPTY, dtype=np.int64)
    first = np.empty(queries, dtype=np.int64)  # a query of each distinct pair
    owner = np.empty(queries, dtype=np.int64)  # each query's distinct pair
    distinct = 0
    for query in range(queries):
        pair = steps[query] * num_cells + cells[query]
        index = kernels.find(memo, pair)
        if index < 0:
            kernels.store(memo, pair, distinct)
            first[distinct] = query
            index = distinct
            distinct += 1
        owner[query] = index
    walked = np.empty(distinct, dtype=np.int64)
    pair_steps, pair_cells = steps[first[:distinct]], cells[first[:distinct]]
    base = counters[kernels.STAMP]
    blocks = (distinct + BLOCK - 1) // BLOCK
    warm = np.zeros(blocks)
    for block in prange(blocks):
        thread = numba.get_thread_id()
        start, stop = block * BLOCK, min((block + 1) * BLOCK, distinct)
        warm[block] = kernels._touch_lists(pair_steps, pair_cells, start, stop, num_cells, table,
                                           slots, mean)  # fmt: skip
        for index in range(start, stop):
            walked[index] = kernels._walk(pair_steps[index], pair_cells[index], root, horizon,
                                          num_cells, state_term, sizes, tree, meta, table, slots,
                                          mean, scratch_int[thread], scratch_float[thread],
                                          base + 1 + index)  # fmt: skip
    counters[kernels.STAMP] = base + distinct
    scratch_float[0, kernels.OWN_VALUE, 0] = warm.sum()
    for query in range(queries):
        nodes[query] = walked[owner[query]]
    return distinct


@njit(nogil=True)
def heads_through_table(steps, cells, num_cells, table):
    """Sum of the queries' list heads, each looked up in the hash table as the kernel does."""
    total = 0
    for query in range(steps.shape[0]):
        pair = steps[query] * num_cells + cells[query]
        total += kernels.find(table, (pair << 32) | kernels.HEAD)
    return total


@njit(nogil=True)
def heads_direct(steps, cells, num_cells, heads):
    """The same sum, read from one head per ``(step, cell)``."""
    total = 0
    for query in range(steps.shape[0]):
        total += heads[steps[query] * num_cells + cells[query]]
    return total


@njit(nogil=True)
def head_array(table, horizon, num_cells):
    """The list head of every ``(step, cell)`` (-1 where none), from the hash table's head rows."""
    heads = np.full(horizon * num_cells, -1, dtype=np.int64)
    for row in range(table.shape[0]):
        key = table[row, 0]
        if key != kernels.EMPTY and (key & kernels.HEAD) == kernels.HEAD:
            heads[key >> 32] = table[row, 1]
    return heads


def capture(num_envs: int, batches: int):
    """The attack's engine and the (steps, cells) of its last select, after ``batches`` batches."""
    env = TransformedEnv(envs.make_env("vehicle5d", batch_size=[num_envs], seed=0),
                         envs.make_attack("vehicle5d", "lcbt"))  # fmt: skip
    seen = {}
    original = CompiledLCBT._select_raw

    def keep(self, steps, cells, step, cell):
        seen["engine"], seen["queries"] = self, (np.array(steps), np.array(cells))
        return original(self, steps, cells, step, cell)

    CompiledLCBT._select_raw = keep
    frames = num_envs * 10
    collector = Collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=frames,
                          total_frames=frames * batches)  # fmt: skip
    for _ in collector:
        pass
    collector.shutdown()
    CompiledLCBT._select_raw = original
    return seen["engine"], seen["queries"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=4096)
    parser.add_argument("--batches", type=int, default=20, help="collected batches of 10 steps")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    numba.set_num_threads(args.threads)
    engine, (steps, cells) = capture(args.envs, args.batches)
    state = engine._state()  # sizes, tree, boxes, meta, table, slots, mean
    sizes, tree, boxes, meta, table, slots, mean = state
    capacity = engine._scratch_int.shape[1]
    scratch_int = np.zeros((args.threads, 3, capacity), dtype=np.int64)
    scratch_float = np.zeros((args.threads, 2, capacity))
    counters = engine._counters
    nodes_one = np.empty(steps.shape[0], dtype=np.int64)
    nodes_threaded = np.empty_like(nodes_one)
    no_actions = np.empty((0, engine.dim), dtype=np.float32)
    flush = np.zeros(8 << 20)

    def one():
        kernels.select(steps, cells, nodes_one, no_actions, engine.horizon, engine.num_cells,
                       engine.delta, engine._state_term, *state, engine._scratch_int,
                       engine._scratch_float, counters)  # fmt: skip

    def threaded():
        return select_threaded(steps, cells, nodes_threaded, engine.horizon, engine.num_cells,
                               engine.delta, engine._state_term, sizes, tree, meta, table, slots,
                               mean, scratch_int, scratch_float, counters)  # fmt: skip

    one()
    distinct = threaded()
    assert np.array_equal(nodes_one, nodes_threaded), "the threaded walks chose other nodes"
    print(f"layer {numba.threading_layer()}, {args.threads} threads; {steps.shape[0]} queries, "
          f"{distinct} distinct pairs, {int(counters[kernels.SLOTS])} slots; same nodes")  # fmt: skip
    times = {"one thread": ([], []), "threaded": ([], [])}
    for _ in range(args.repeats):
        for name, call in (("one thread", one), ("threaded", threaded)):
            flush += 1.0
            wall, cpu = time.perf_counter(), time.process_time()
            call()
            times[name][0].append(time.perf_counter() - wall)
            times[name][1].append(time.process_time() - cpu)
    for name, (wall, cpu) in times.items():
        print(f"{name}: median {statistics.median(wall) * 1e6:.0f} us wall, "
              f"{statistics.median(cpu) * 1e6:.0f} us CPU a call")  # fmt: skip
    ratio = statistics.median(times["threaded"][0]) / statistics.median(times["one thread"][0])
    print(f"threaded / one thread, wall: {ratio:.2f}; load averages {os.getloadavg()}")
    pid = os.fork()
    if pid == 0:
        try:
            threaded()
            os._exit(0 if np.array_equal(nodes_one, nodes_threaded) else 3)
        except BaseException:
            os._exit(2)
    _, status = os.waitpid(pid, 0)
    print(f"threaded kernel in a forked child: exit status {os.waitstatus_to_exitcode(status)}")
    heads = head_array(table, engine.horizon, engine.num_cells)
    lookups = {
        "heads through the hash table": lambda: heads_through_table(
            steps, cells, engine.num_cells, table
        ),
        "heads from a direct array": lambda: heads_direct(steps, cells, engine.num_cells, heads),
    }
    assert len({call() for call in lookups.values()}) == 1, "the two ways read other heads"
    walls = {name: [] for name in lookups}
    for _ in range(args.repeats):
        for name, call in lookups.items():
            flush += 1.0
            wall = time.perf_counter()
            call()
            walls[name].append(time.perf_counter() - wall)
    print(f"hash table of {table.shape[0]} rows, {heads.shape[0]} (step, cell) pairs:")
    for name, wall in walls.items():
        print(f"{name}: median {statistics.median(wall) * 1e6:.0f} us a batch of queries")


if __name__ == "__main__":
    main()
