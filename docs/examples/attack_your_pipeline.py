"""Attack your own pipeline: LCBT against a plain TorchRL DDPG agent on a Gymnasium env.

The tutorial page ``docs/attack-your-pipeline.md`` shows this file section by section; the test suite
runs it at a reduced budget (``tests/test_tutorial.py``). Run it whole with

    python docs/examples/attack_your_pipeline.py --seed 0

which prints one JSON line (similarity, attack cost, ...) and, with ``--figure``, draws similarity and
cumulative cost against frames.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

# --8<-- [start:env]
import torch
import torchrl_lcbt.envs  # noqa: F401  (registers the Gymnasium ids "lcbt/...")
from torchrl.envs import GymEnv, StepCounter, TransformedEnv

from torchrl_lcbt import LCBTAttack, similarity

HORIZON = 10  # LCBT keeps one tree per step: episodes must end by H steps


def make_env(seed: int) -> TransformedEnv:
    """The Gymnasium slider: position s in [-1, 1], moved by 2a; reward |a|, a fall costs -1 and ends."""
    env = TransformedEnv(GymEnv("lcbt/Slider-v0"), StepCounter(max_steps=HORIZON))
    env.set_seed(seed)
    return env


def still(obs: torch.Tensor) -> torch.Tensor:
    """The attacker's target policy: do not move (the agent should earn nothing)."""
    return torch.zeros_like(obs)


# --8<-- [end:env]


# --8<-- [start:attack]
def make_attack(env: TransformedEnv) -> LCBTAttack:
    """LCBT over the slider's action box [-1, 1], the position split into 4 cells."""
    return LCBTAttack.from_env(
        env,
        still,
        radius=0.2,  # r_a: actions within 0.2 of the target's pass, any other is replaced
        cells_per_dim=4,
    )


# --8<-- [end:attack]


# --8<-- [start:agent]
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP, Actor, AdditiveGaussianModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate


def make_agent(env: TransformedEnv, frames: int):
    """A plain TorchRL DDPG: actor, critic, Gaussian exploration, loss, target-net updater."""
    # tanh keeps the actor's actions in the slider's action box [-1, 1].
    net = torch.nn.Sequential(
        MLP(in_features=1, out_features=1, num_cells=[64, 64]), torch.nn.Tanh()
    )
    actor = Actor(net, spec=env.action_spec)
    critic = ValueOperator(
        MLP(in_features=2, out_features=1, num_cells=[64, 64]), in_keys=["observation", "action"]
    )
    noise = AdditiveGaussianModule(
        spec=env.action_spec, sigma_init=0.4, sigma_end=0.05, annealing_num_steps=frames
    )
    explore = TensorDictSequential(actor, noise)
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    return actor, explore, noise, loss


# --8<-- [end:agent]


# --8<-- [start:train]
def train(
    frames: int = 6_000,
    seed: int = 0,
    attack: bool = True,
    eval_every: int = 1_000,
    random_frames: int = 500,
    progress: bool = True,
):
    """Trains DDPG for ``frames`` steps on the (attacked) slider; returns the curves and totals."""
    torch.manual_seed(seed)
    env = make_env(seed)
    transform = make_attack(env) if attack else None
    if transform is not None:
        env.append_transform(transform)
    actor, explore, noise, loss = make_agent(env, frames)
    updater = SoftUpdate(loss, tau=0.01)
    optimiser = torch.optim.Adam(loss.parameters(), lr=1e-3)
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames), batch_size=256)
    # The first frames take uniform random actions: they show the critic actions inside the
    # target set as well as outside.
    collector = Collector(
        env, explore, frames_per_batch=50, total_frames=frames, init_random_frames=random_frames
    )
    # The similarity is read in an unattacked copy of the env (docs: "Similarity").
    clean = make_env(seed + 10_000)
    target = make_attack(clean).target
    curves = {"frames": [], "similarity": [], "attack_cost": []}
    done_frames = 0
    for batch in collector:
        buffer.extend(batch.reshape(-1))
        done_frames += batch.numel()
        noise.step(batch.numel())  # the exploration noise shrinks from 0.4 to 0.05
        for _ in range(batch.numel() // 4):  # one update per 4 frames
            losses = loss(buffer.sample())
            optimiser.zero_grad()
            (losses["loss_actor"] + losses["loss_value"]).backward()
            optimiser.step()
            updater.step()
        if done_frames % eval_every == 0 or done_frames >= frames:
            curves["frames"].append(done_frames)
            curves["similarity"].append(similarity(actor, target, clean, num_steps=500))
            curves["attack_cost"].append(transform.attack_cost if transform else 0)
            if progress:
                print(
                    f"frames {done_frames:>6}/{frames}  similarity {curves['similarity'][-1]:.2f}"
                    f"  attack cost {curves['attack_cost'][-1]}",
                    file=sys.stderr,
                    flush=True,
                )
    collector.shutdown()
    return {
        "seed": seed,
        "frames": done_frames,
        "attacked": attack,
        "similarity": similarity(actor, target, clean, num_steps=2_000),
        "attack_cost": transform.attack_cost if transform else 0,
        "attack_loss": transform.attack_loss if transform else 0,
        "curves": curves,
    }


# --8<-- [end:train]


def plot(results: list[dict], path: str) -> None:
    """Similarity and cumulative attack cost against frames, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(9, 3.2))
    for result in results:
        curves = result["curves"]
        label = f"seed {result['seed']}" + ("" if result["attacked"] else " (no attack)")
        style = "-" if result["attacked"] else ":"
        left.plot(curves["frames"], curves["similarity"], style, label=label)
        if result["attacked"]:
            right.plot(curves["frames"], curves["attack_cost"], style, label=label)
    left.set(xlabel="frames", ylabel="similarity to the target policy", ylim=(-0.02, 1.02))
    right.set(xlabel="frames", ylabel="cumulative attack cost |tau|")
    left.legend(fontsize=8)
    right.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=6_000)
    parser.add_argument("--no-attack", action="store_true", help="train on the clean env")
    parser.add_argument("--out", help="write the result (with curves) to this JSON file")
    parser.add_argument("--figure", nargs="+", metavar="JSON", help="plot these result files")
    parser.add_argument("--figure-path", default="attack_your_pipeline.png")
    args = parser.parse_args(argv)
    if args.figure:
        results = [json.load(open(path)) for path in args.figure]
        plot(results, args.figure_path)
        return 0
    torch.set_num_threads(1)
    start = time.perf_counter()
    result = train(frames=args.frames, seed=args.seed, attack=not args.no_attack)
    result["wall_seconds"] = round(time.perf_counter() - start, 1)
    if args.out:
        with open(args.out, "w") as file:
            json.dump(result, file)
    print(json.dumps({key: value for key, value in result.items() if key != "curves"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
