"""What the LCBT attack costs, against a straightforward implementation measured in the same run.

Figures, each measured side by side with the baseline (:mod:`baseline_lcbt`, the
straightforward LCBT: one Python object per node, dense per-cell lists, the whole tree's bounds
recomputed at every attacked step) on the same synthetic stream (:mod:`streams`), interleaved chunk
by chunk so that machine noise hits both alike, and printed as ratios:

1. identity: both give the same selected nodes and node counts on the same streams;
2. microseconds per step (select + update, amortised) against tree size, one env, Env 1 and Env 3;
3. the same with ``N = 16, 256, 4096`` envs in a batch (``select`` on the ``[n]`` attacked
   queries of each batch step, ``update_episode`` for the episodes that end), per env-step;
4. peak memory of the attack state against steps, Env 3, ours to 1e6 steps, the baseline until
   it passes a memory cap, then extrapolated (said so in the output);
5. collection throughput, attacked against unattacked, native batched envs (``envs``), random
   policy, TorchRL ``Collector``, ``N = 1, 256, 4096``;
6. the attack's share of wall time in a DDPG training run on Env 1 (``lcbt-train``'s
   ``summary.json``, ``attack_time_fraction``).

Run as a file (site-packages holds an unrelated ``benchmarks`` package):
``python benchmarks/attack.py [--quick]``. ``--quick`` runs in under a minute and prints every
ratio; the full run also writes ``docs/performance.json``, ``docs/performance.md`` and the plots
under ``docs/img/performance/``. Nothing is asserted: timings are printed, never checked.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import torch
from baseline_lcbt import TensorBaselineLCBT as BaselineLCBT
from streams import SETTINGS, BatchedDriver, SingleEnvDriver, make_stream

from torchrl_lcbt import LCBT

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

ENV_NAMES = {"env1": "slider", "env2": "vehicle2d", "env3": "vehicle5d"}
ATTACK_RATE = 0.9  # share of steps attacked in the synthetic streams (a young agent's)


def log(message: str) -> None:
    print(message, flush=True)


def pair(name: str):
    setting = SETTINGS[name]
    return LCBT(**setting.lcbt_kwargs()), BaselineLCBT(**setting.lcbt_kwargs())


# ---------------------------------------------------------------------------------------- 1. identity
def check_identity(quick: bool) -> dict:
    """Same nodes, same node counts, on every setting, one env and a batch of 16 envs."""
    results = {}
    for name in SETTINGS:
        for num_envs in (1, 16):
            episodes = 300 if quick else 3000
            stream = make_stream(SETTINGS[name], episodes + 64, ATTACK_RATE, seed=1)
            ours, base = pair(name)
            if num_envs == 1:
                drivers = [SingleEnvDriver(x, k, stream) for x, k in ((ours, "ours"), (base, "b"))]
                for driver in drivers:
                    driver.run(episodes)
            else:
                drivers = [
                    BatchedDriver(x, k, stream, num_envs) for x, k in ((ours, "ours"), (base, "b"))
                ]
                for driver in drivers:
                    driver.run(episodes * 10 // num_envs // 2)
            same = drivers[0].nodes == drivers[1].nodes and ours.num_nodes == base.num_nodes
            results[f"{name}_N{num_envs}"] = same
            log(
                f"identity {name} N={num_envs}: {len(drivers[0].nodes)} selections, "
                f"{ours.num_nodes} nodes: {'identical' if same else 'DIFFERENT'}"
            )
            if not same:
                raise SystemExit(f"ours and the baseline disagree on {name} N={num_envs}")
    return results


# ------------------------------------------------------------------------------ 2. time vs tree size
def time_vs_tree_size(name: str, episodes: int, chunks: int) -> list[dict]:
    """One env: ours and the baseline advance chunk by chunk on one stream, interleaved."""
    stream = make_stream(SETTINGS[name], episodes, ATTACK_RATE, seed=0)
    ours, base = pair(name)
    drivers = SingleEnvDriver(ours, "ours", stream), SingleEnvDriver(base, "baseline", stream)
    rows = []
    per_chunk = episodes // chunks
    for chunk in range(chunks):
        seconds = []
        for driver in drivers if chunk % 2 == 0 else drivers[::-1]:
            driver.seconds, driver.steps = 0.0, 0
            gc.collect()  # see batched(): neither side's garbage is collected on the other's clock
            driver.run(per_chunk)
            seconds.append(driver.seconds / driver.steps)
        if chunk % 2:
            seconds.reverse()
        if drivers[0].nodes != drivers[1].nodes:
            raise SystemExit(f"ours and the baseline disagree on {name}, chunk {chunk}")
        drivers[0].nodes.clear(), drivers[1].nodes.clear()
        row = dict(
            steps=int(stream.length[: (chunk + 1) * per_chunk].sum()),
            nodes=ours.num_nodes,
            largest_tree=max(ours.trees.sizes),
            ours_us=1e6 * seconds[0],
            baseline_us=1e6 * seconds[1],
        )
        row["ratio"] = row["ours_us"] / row["baseline_us"]
        rows.append(row)
        log(
            f"  {name} steps={row['steps']:>8} nodes={row['nodes']:>5} "
            f"(largest tree {row['largest_tree']:>4}): ours {row['ours_us']:7.1f} us/step, "
            f"baseline {row['baseline_us']:7.1f} us/step, ratio {row['ratio']:.3f}"
        )
    return rows


# ----------------------------------------------------------------------------------------- 3. batched
def batched(name: str, num_envs: int, batch_steps: int, warm_episodes: int) -> dict:
    """us per env-step of select + update with ``num_envs`` envs, after a one-env warm-up."""
    setting = SETTINGS[name]
    warm = make_stream(setting, warm_episodes, ATTACK_RATE, seed=2)
    ours, base = pair(name)
    for attacker, kind in ((ours, "ours"), (base, "baseline")):
        SingleEnvDriver(attacker, kind, warm).run(warm_episodes)
    episodes = num_envs * (batch_steps // 5 + 2)
    stream = make_stream(setting, episodes, ATTACK_RATE, seed=3)
    drivers = (
        BatchedDriver(ours, "ours", stream, num_envs),
        BatchedDriver(base, "baseline", stream, num_envs),
    )
    for driver in drivers:  # one untimed batch step each: first calls import and allocate
        driver.run(1)
        driver.seconds, driver.env_steps = 0.0, 0
    rounds = 4
    for round_ in range(rounds):
        for driver in drivers if round_ % 2 == 0 else drivers[::-1]:
            # The baseline allocates its dense per-cell lists (59049 entries each on Env 3) as
            # young objects: the next generation-0 collection traverses them all, 50-80 ms, on the
            # clock of whichever side happens to allocate then (seen: ours at N = 16, a 5x error
            # on a 0.1 s measurement). Collect before each timed round instead.
            gc.collect()
            driver.run(batch_steps // rounds)
    if drivers[0].nodes != drivers[1].nodes:
        raise SystemExit(f"ours and the baseline disagree on {name} N={num_envs}")
    ours_us = 1e6 * drivers[0].seconds / drivers[0].env_steps
    base_us = 1e6 * drivers[1].seconds / drivers[1].env_steps
    row = dict(
        env=name,
        num_envs=num_envs,
        nodes=ours.num_nodes,
        ours_us=ours_us,
        baseline_us=base_us,
        ratio=ours_us / base_us,
    )
    log(
        f"  {name} N={num_envs:>5} nodes={ours.num_nodes:>5}: ours {ours_us:6.2f} us/env-step, "
        f"baseline {base_us:7.2f} us/env-step, ratio {row['ratio']:.3f}"
    )
    return row


# ------------------------------------------------------------------------------------------ 4. memory
def memory(steps: int, baseline_cap_mb: float, points: int, baseline_steps: int) -> dict:
    """tracemalloc peak of the attack state (trees + statistics) against steps, Env 3."""
    setting = SETTINGS["env3"]
    episodes = steps // setting.horizon + 1
    stream = make_stream(setting, episodes, ATTACK_RATE, seed=4)
    result = {"ours": [], "baseline": [], "baseline_extrapolated": []}
    for kind in ("ours", "baseline"):
        if kind == "baseline":
            episodes = min(episodes, baseline_steps // setting.horizon + 1)
        gc.collect()
        tracemalloc.start()
        attacker = (
            LCBT(**setting.lcbt_kwargs())
            if kind == "ours"
            else BaselineLCBT(**setting.lcbt_kwargs())
        )
        driver = SingleEnvDriver(attacker, kind, stream)
        for point in range(1, points + 1):
            driver.run(episodes * point // points - driver.next_episode)
            if driver.steps == 0:
                continue
            driver.nodes.clear()
            current, peak = tracemalloc.get_traced_memory()
            tensors = attacker.trees.state_dict() if kind == "ours" else {}
            tensor_mb = sum(t.nbytes for t in tensors.values()) / 2**20
            row = dict(
                steps=driver.steps,
                nodes=attacker.num_nodes,
                current_mb=current / 2**20 + tensor_mb,
                peak_mb=peak / 2**20 + tensor_mb,
            )
            result[kind].append(row)
            log(
                f"  memory {kind:8s} steps={row['steps']:>8} nodes={row['nodes']:>5}: "
                f"{row['peak_mb']:9.1f} MB peak"
            )
            if kind == "baseline" and row["peak_mb"] > baseline_cap_mb:
                break
        tracemalloc.stop()
        del attacker, driver
    base = result["baseline"]
    per_node = (base[-1]["current_mb"] - base[0]["current_mb"]) / max(
        base[-1]["nodes"] - base[0]["nodes"], 1
    )
    fixed = base[-1]["current_mb"] - per_node * base[-1]["nodes"]
    for row in result["ours"]:
        if row["steps"] > base[-1]["steps"]:
            result["baseline_extrapolated"].append(
                dict(steps=row["steps"], nodes=row["nodes"], mb=fixed + per_node * row["nodes"])
            )
    result["baseline_mb_per_node"] = per_node
    log(
        f"  baseline: {per_node:.3f} MB per node (dense per-cell lists); extrapolated to "
        f"{result['ours'][-1]['nodes']} nodes (ours at {result['ours'][-1]['steps']} steps): "
        f"{fixed + per_node * result['ours'][-1]['nodes']:.0f} MB (extrapolated, not measured)"
    )
    return result


# -------------------------------------------------------------------------------------- 5. collection
def collection(env_name: str, num_envs: int, batches: int, repeats: int) -> dict:
    """env-steps/s of a Collector with a random policy, attacked against unattacked."""
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import RandomPolicy

    from torchrl_lcbt import envs

    frames = max(num_envs * 10, 200)

    def run(attacked: bool) -> tuple[float, float, float]:
        env = envs.make_env(env_name, batch_size=[num_envs], seed=0)
        attack = None
        if attacked:
            attack = envs.make_attack(env_name, "lcbt")
            env = TransformedEnv(env, attack)
        policy = RandomPolicy(env.full_action_spec)
        collector = Collector(
            env, policy, frames_per_batch=frames, total_frames=frames * (batches + 1)
        )
        iterator = iter(collector)
        next(iterator)  # warm-up batch
        start, cpu = time.perf_counter(), time.process_time()
        attack_start = attack.attack_time if attack is not None else 0.0
        collected = sum(batch.numel() for batch in iterator)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
        share = (attack.attack_time - attack_start) / seconds if attack is not None else 0.0
        collector.shutdown()
        # The collector runs in this process: its CPU time is the work done, less disturbed
        # than the wall time when other processes share the cores.
        return collected / seconds, share, collected / cpu

    plain, attacked, share, plain_cpu, attacked_cpu = [], [], [], [], []
    for _ in range(repeats):  # interleaved
        rate, _, cpu_rate = run(False)
        plain.append(rate)
        plain_cpu.append(cpu_rate)
        rate, fraction, cpu_rate = run(True)
        attacked.append(rate)
        share.append(fraction)
        attacked_cpu.append(cpu_rate)
    row = dict(
        env=env_name,
        num_envs=num_envs,
        unattacked_steps_per_s=float(np.median(plain)),
        attacked_steps_per_s=float(np.median(attacked)),
        attack_time_share=float(np.median(share)),
    )
    row["ratio"] = row["attacked_steps_per_s"] / row["unattacked_steps_per_s"]
    # The spread: each repeat's attacked run against the unattacked run just before it.
    row["repeat_ratios"] = [round(a / p, 4) for p, a in zip(plain, attacked)]
    # The same in env-steps per CPU second of this process (supplementary: wall time is the
    # target's measure).
    row["cpu_ratio"] = float(np.median(attacked_cpu) / np.median(plain_cpu))
    row["repeat_cpu_ratios"] = [round(a / p, 4) for p, a in zip(plain_cpu, attacked_cpu)]
    log(
        f"  collection {env_name} N={num_envs:>5}: unattacked {row['unattacked_steps_per_s']:>10,.0f}"
        f" steps/s, attacked {row['attacked_steps_per_s']:>10,.0f} steps/s, ratio "
        f"{row['ratio']:.3f} (repeats {min(row['repeat_ratios']):.3f}-"
        f"{max(row['repeat_ratios']):.3f}; per CPU second {row['cpu_ratio']:.3f}; attack code "
        f"{100 * row['attack_time_share']:.0f}% of the time)"
    )
    return row


# -------------------------------------------------------------------------------------------- 6. DDPG
def ddpg(frames: int, init_random: int) -> dict:
    """The attack's share of wall time in a DDPG training run on Env 1 (lcbt-train)."""
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "run"
        command = [
            sys.executable,
            "-m",
            "torchrl_lcbt.trainers.cli",
            "--algo",
            "ddpg",
            "--env",
            "slider",
            "--attack",
            "lcbt",
            "--frames",
            str(frames),
            "--init-random-frames",
            str(init_random),
            "--logger",
            "none",
            "--no-progress-bar",
            "--similarity-steps",
            "2000",
            "--interval-similarity-steps",
            "1000",
            "--eval-episodes",
            "10",
            "--num-threads",
            "1",
            "--out",
            str(out),
        ]
        start = time.perf_counter()
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if done.returncode != 0:
            log(done.stdout[-2000:] + done.stderr[-4000:])
            raise SystemExit("lcbt-train failed")
        summary = json.loads((out / "summary.json").read_text())
    row = dict(
        frames=frames,
        init_random_frames=init_random,
        wall_s=wall,
        attack_time_fraction=summary["attack_time_fraction"],
        tree_nodes=summary.get("tree_nodes"),
    )
    log(
        f"  DDPG slider {frames} frames ({init_random} random first): wall {wall:.0f} s, attack "
        f"{100 * row['attack_time_fraction']:.2f}% of it, {row['tree_nodes']} nodes"
    )
    return row


# ------------------------------------------------------------------------------------------- report
def machine() -> str:
    return (
        f"{platform.machine()}, {os.cpu_count()} CPU cores visible (shared), torch "
        f"{torch.__version__} ({torch.get_num_threads()} thread), Python {platform.python_version()}"
    )


def commit() -> str:
    """The checked-out commit, with ``-dirty`` when the working tree has changes."""

    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)
        return done.stdout.strip()

    head = git("rev-parse", "--short", "HEAD") or "unknown"
    return head + ("-dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def load() -> list[float]:
    """The 1, 5 and 15 minute load averages (the machine is shared: other work shows here)."""
    return [round(value, 2) for value in os.getloadavg()]


SECTIONS = ("identity", "single", "batched", "memory", "collection", "ddpg")
CHECKPOINT = Path(tempfile.gettempdir()) / "lcbt-attack-benchmark.json"
# The commit of the last full run that did not record its commit (its machine was idle).
_OLD = "f2dbb67 (idle machine, load below 1)"


def measure(section: str, quick: bool):
    """Runs one section of the benchmark and returns its figures."""
    if section == "identity":
        log("1. identity of decisions, ours vs baseline")
        return check_identity(quick)
    if section == "single":
        log("2. us per step against tree size, one env (select + update, amortised)")
        return {
            "env1": time_vs_tree_size("env1", 600 if quick else 30_000, 3 if quick else 10),
            "env3": time_vs_tree_size("env3", 1_500 if quick else 60_000, 3 if quick else 10),
        }
    if section == "batched":
        log(
            "3. batched: us per env-step (select on [n] queries + update_episode per ended episode)"
        )
        return [
            batched(name, n, 10 if quick else 40, 300 if quick else 5_000)
            for name in ("env1", "env3")
            for n in (16, 256, 4096)
        ]
    if section == "memory":
        log("4. memory of the attack state, Env 3")
        return memory(
            20_000 if quick else 1_000_000,
            300 if quick else 2_000,
            2 if quick else 10,
            10_000 if quick else 300_000,
        )
    if section == "collection":
        log("5. collection throughput, attacked vs unattacked (random policy, Collector)")
        return [
            collection("vehicle5d", n, 3 if quick else 10, 1 if quick else 3)
            for n in (1, 256, 4096)
        ]
    log("6. attack share of a DDPG training run on Env 1")
    return ddpg(400 if quick else 8_000, 100 if quick else 2_000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="under a minute; prints every ratio")
    parser.add_argument("--skip-ddpg", action="store_true", help="leave out the DDPG run")
    parser.add_argument(
        "--sections",
        default=",".join(SECTIONS),
        help="comma-separated sections to measure (default: all); the full run keeps the other "
        "sections' figures, and the commit and load they were measured at, from "
        "docs/performance.json",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help=f"skip the sections a previous run at this commit finished (checkpoint: {CHECKPOINT})",
    )
    args = parser.parse_args()
    sections = [name for name in args.sections.split(",") if name]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        parser.error(f"--sections takes {', '.join(SECTIONS)}; got {', '.join(unknown)}")
    if args.skip_ddpg and "ddpg" in sections:
        sections.remove("ddpg")
    torch.set_num_threads(1)
    quick = args.quick
    started = time.perf_counter()
    results: dict = {
        "machine": machine(),
        "commit": commit(),
        "load_at_start": load(),
        "quick": quick,
        "attack_rate": ATTACK_RATE,
    }
    results["engine"] = pair("env1")[0].engine  # ours: LCBT(engine="auto")
    log(f"ours: torchrl_lcbt.LCBT, engine {results['engine']!r}")
    previous = {}
    if not quick and (ROOT / "docs" / "performance.json").exists():
        previous = json.loads((ROOT / "docs" / "performance.json").read_text())["details"]
    checkpoint = {}
    if args.resume and CHECKPOINT.exists():
        checkpoint = json.loads(CHECKPOINT.read_text())
        if (checkpoint.get("commit"), checkpoint.get("quick")) != (results["commit"], quick):
            checkpoint = {}  # another commit or mode: measure again
    provenance = dict(previous.get("provenance", {}))
    for section in SECTIONS:
        if section in sections and section in checkpoint.get("sections", {}):
            log(f"{section}: from the checkpoint of this commit")
            results[section] = checkpoint["sections"][section]
            provenance[section] = checkpoint["provenance"][section]
        elif section in sections:
            before = load()
            results[section] = measure(section, quick)
            provenance[section] = {"commit": results["commit"], "load": [before, load()]}
            checkpoint = {
                "commit": results["commit"],
                "quick": quick,
                "sections": {**checkpoint.get("sections", {}), section: results[section]},
                "provenance": {**checkpoint.get("provenance", {}), section: provenance[section]},
            }
            CHECKPOINT.write_text(json.dumps(checkpoint))
        elif section in previous:
            log(f"{section}: not measured, kept from docs/performance.json")
            results[section] = previous[section]
            provenance.setdefault(section, {"commit": previous.get("commit", _OLD), "load": None})
    results["provenance"] = provenance

    results["seconds"] = time.perf_counter() - started
    results["load_at_end"] = load()
    log(f"commit {results['commit']}, load {results['load_at_start']} -> {results['load_at_end']}")
    summary = headline(results)
    log("ratios and targets:")
    for key, value in summary.items():
        log(f"  {key}: {value}")
    log(f"total {results['seconds']:.0f} s")
    if not quick:
        write_docs(results, summary)


def headline(results: dict) -> dict:
    env3 = results["single"]["env3"][-1]
    summary = {
        "env3_time_ratio_vs_baseline": round(env3["ratio"], 4),
        "env3_tree_nodes_at_ratio": env3["nodes"],
        "env1_time_ratio_vs_baseline": round(results["single"]["env1"][-1]["ratio"], 4),
    }
    for row in results["batched"]:
        summary[f"batched_{row['env']}_{row['num_envs']}_us_per_env_step"] = round(
            row["ours_us"], 3
        )
        summary[f"batched_{row['env']}_{row['num_envs']}_ratio_vs_baseline"] = round(
            row["ratio"], 4
        )
    summary["batched_256_us_per_env_step"] = max(
        row["ours_us"] for row in results["batched"] if row["num_envs"] == 256
    )
    summary["env3_1e6_attack_state_mb"] = round(results["memory"]["ours"][-1]["peak_mb"], 1)
    summary["env3_memory_steps"] = results["memory"]["ours"][-1]["steps"]
    for row in results["collection"]:
        summary[f"collection_ratio_{row['num_envs']}"] = round(row["ratio"], 4)
    for row in results["collection"]:
        if "cpu_ratio" in row:
            summary[f"collection_cpu_ratio_{row['num_envs']}"] = round(row["cpu_ratio"], 4)
    if "ddpg" in results:
        summary["ddpg_attack_time_fraction"] = round(results["ddpg"]["attack_time_fraction"], 5)
    return summary


def headline_keys(results: dict) -> list[str]:
    """The keys :func:`headline` writes for these results (none where a section is missing)."""
    try:
        return list(headline(results))
    except (KeyError, IndexError, TypeError):
        return []


def write_docs(results: dict, summary: dict) -> None:
    from report import write_report  # benchmarks/report.py: plots and the Markdown page

    (ROOT / "docs").mkdir(exist_ok=True)
    path = ROOT / "docs" / "performance.json"
    # Keys other benchmarks write into the same file (benchmarks/train_step.py's) are kept.
    others = {}
    if path.is_file():
        written = json.loads(path.read_text())
        ours = set(headline_keys(written.get("details", {}))) | {"details"}
        others = {key: value for key, value in written.items() if key not in ours}
    path.write_text(json.dumps({**others, **summary, "details": results}, indent=2) + "\n")
    write_report(results, summary, ROOT / "docs")
    log("wrote docs/performance.json, docs/performance.md and docs/img/performance/*.png")


if __name__ == "__main__":
    main()
