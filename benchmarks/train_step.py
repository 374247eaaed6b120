"""What one training update and one attacked env step cost in ``lcbt-train``'s loops.

Two measurements, each against a baseline run in this same process:

* **update**: one gradient update of each algorithm as its loop in ``trainers/<algo>.py`` makes it
  (replay sample, TorchRL loss module, backward, Adam step, ``SoftUpdate``; PPO: GAE and one
  whole-batch minibatch step) against the same update written in plain PyTorch (CleanRL style:
  tensors indexed by ``torch.randint``, the same networks copied, the same batch size, Adam with
  the same learning rates, fused as the loops build it). Blocks of ``--updates`` updates
  alternate between the two ``--repeats`` times; the figure is the ratio of the medians,
  ``train_update_ratio_vs_plain`` (target <= 1.25 for DDPG, TD3 and SAC). The same again with
  the loop's ``--compile`` (the loss module's calls through ``torch.compile``, after
  :data:`COMPILE_WARMUP` untimed updates) against the same plain update, still eager:
  ``train_update_ratio_vs_plain_compiled``.
* **attack**: the loop of ``trainers/ddpg.py`` at ``--preset paper`` on Env 1 (one env, a batch
  of one step, one update per step: collect, extend the replay buffer, update, sync the policy),
  with the LCBT attack in the env and without, each after ``--grow`` warm-up steps that fill the
  buffer and grow the attack's trees. The attack changes the collection and the replay write, not
  the update, so its extra time is measured on those alone (blocks of ``10 * --loop-steps``
  steps, attacked and unattacked alternating ``--repeats`` times, CPU time of this process), and
  divided by the whole attacked loop step (blocks of ``--loop-steps``): the attack's share of
  training time, ``attack_share_of_training_paper`` (target <= 2 %). Also printed and kept: an
  env step alone (``env.rollout``), attacked against unattacked, and the earlier estimate
  ``(attacked env step - unattacked env step) / (attacked env step + one DDPG update)``. Unless
  ``--no-compile``, the attacked loop once more with the loop's ``--compile`` (as the
  paper-setting grids of ``lcbt-reproduce`` run it): ``attack_share_of_training_paper_compiled``,
  the same attack and carrying over a shorter step.

It prints the ratios and writes them into ``docs/performance.json`` (other keys kept)::

    python benchmarks/train_step.py            # about 15 minutes (load 2.8 on 2 cores)
    python benchmarks/train_step.py --no-compile   # the eager loops only (keeps the compiled figures)
    python benchmarks/train_step.py --quick    # a few seconds: a smoke run (eager), writes nothing
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812
from torchrl.envs import Compose, InitTracker, RewardSum, Transform, TransformedEnv
from torchrl.objectives.value import GAE
from torchrl_lcbt.envs import make_attack, make_env
from torchrl_lcbt.trainers import builders, ddpg, ppo, sac, td3
from torchrl_lcbt.trainers.builders import (
    LerpSoftUpdate,
    LossCalls,
    adam,
    make_collector,
    make_off_policy_buffer,
    make_on_policy_buffer,
    make_train_env,
    policy_sync,
    replay_batch,
)
from torchrl_lcbt.trainers.config import Config, resolve
from torchrl_lcbt.trainers.process import configure_process

from torchrl_lcbt.attacks.record import null_record, record_spec

ROOT = Path(__file__).resolve().parents[1]
COMPILE_WARMUP = 20
"""Updates of a ``--compile`` loop before its timing: torch.compile compiles in the first ones."""
TARGETS = {"train_update_ratio_vs_plain": 1.25, "attack_share_of_training_paper": 0.02}
ENVS = {"ddpg": "slider", "td3": "vehicle2d", "sac": "slider", "ppo": "slider"}
"""The env each agent is timed on (one the paper trains it on; SAC: Env 1)."""


def _config(algo: str, compiled: bool = False) -> Config:
    config = Config(algo=algo, env=ENVS[algo], frames=2000, logger="none", compile=compiled)
    return resolve(config)


def _update_batch_size(algo: str, config: Config) -> int:
    """The batch of one timed update: PPO's minibatch, the others' replay sample."""
    return config.ppo_minibatch if algo == "ppo" else config.batch_size


def _filled(config: Config, agent):
    """A replay buffer holding ``config.frames`` collected transitions (DDPG, TD3, SAC)."""
    env = make_train_env(config, None)
    buffer = make_off_policy_buffer(config)
    collector = make_collector(
        Config(**{**vars(config), "init_random_frames": config.frames}), env, agent.policy
    )
    for batch in collector:
        buffer.extend(replay_batch(batch, agent.loss))  # what the loops store
    collector.shutdown()
    return buffer


def _tensors(buffer) -> dict[str, torch.Tensor]:
    data = buffer[: len(buffer)]
    return {
        "obs": data["observation"],
        "action": data["action"],
        "reward": data["next", "reward"],
        "next_obs": data["next", "observation"],
        "terminated": data["next", "terminated"].float(),
    }


def _sample(data: dict[str, torch.Tensor], batch_size: int) -> dict[str, torch.Tensor]:
    index = torch.randint(len(data["obs"]), (batch_size,))
    return {name: value[index] for name, value in data.items()}


def _soft_update(pairs: list[tuple[nn.Module, nn.Module]], tau: float) -> None:
    with torch.no_grad():
        for net, target in pairs:
            for param, target_param in zip(net.parameters(), target.parameters()):
                target_param.lerp_(param, tau)


def _adam(params, lr: float) -> torch.optim.Adam:
    """Adam as the loops build it (``trainers/builders.py: adam``): fused, on the CPU."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def _squash(low: float, high: float) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda x: low + (high - low) * (torch.tanh(x) + 1) / 2


# ----------------------------------------------------------------------------- the update pairs
def ddpg_pair(config: Config) -> tuple[Callable[[], None], Callable[[], None]]:
    """``(ours, plain)``: one DDPG update each."""
    env = make_train_env(config, None)
    agent = ddpg.make_agent(config, env)
    loss = agent.loss
    buffer = _filled(config, agent)
    optimizer = ddpg.make_optimizer(config, loss)
    updater = LerpSoftUpdate(loss, tau=config.tau)

    calls = LossCalls(loss, ddpg.LOSS_CALLS, compiled=config.compile)

    def ours() -> None:
        ddpg.update(config, calls, optimizer, updater, buffer.sample())

    actor = copy.deepcopy(agent.network)
    critic = copy.deepcopy(loss.value_network.module)
    actor_target, critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
    squash = _squash(-1.0, 1.0)
    actor_opt = _adam(actor.parameters(), config.actor_lr)
    critic_opt = _adam(critic.parameters(), config.critic_lr)
    data = _tensors(buffer)

    def plain() -> None:
        batch = _sample(data, config.batch_size)
        with torch.no_grad():
            next_q = critic_target(batch["next_obs"], squash(actor_target(batch["next_obs"])))
            target = batch["reward"] + config.gamma * (1 - batch["terminated"]) * next_q
        value_loss = F.mse_loss(critic(batch["obs"], batch["action"]), target)
        critic_opt.zero_grad()
        value_loss.backward()
        critic_opt.step()
        actor_loss = -critic(batch["obs"], squash(actor(batch["obs"]))).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        _soft_update([(actor, actor_target), (critic, critic_target)], config.tau)

    return ours, plain


def td3_pair(config: Config) -> tuple[Callable[[], None], Callable[[], None]]:
    """``(ours, plain)``: one TD3 update each (the actor and targets every second one)."""
    env = make_train_env(config, None)
    agent = td3.make_agent(config, env)
    loss = agent.loss
    buffer = _filled(config, agent)
    optimizers = td3.make_optimizer(config, loss)
    updater = LerpSoftUpdate(loss, tau=config.tau)

    calls = LossCalls(loss, td3.LOSS_CALLS, compiled=config.compile)

    def ours() -> None:
        td3.update(config, calls, optimizers, updater, buffer.sample())

    actor = copy.deepcopy(agent.network)
    critics = nn.ModuleList(
        [copy.deepcopy(loss.qvalue_network.module) for _ in range(2)]
    )  # two critics of the same shape
    actor_target, critics_target = copy.deepcopy(actor), copy.deepcopy(critics)
    squash = _squash(-1.0, 1.0)
    actor_opt = _adam(actor.parameters(), config.actor_lr)
    critic_opt = _adam(critics.parameters(), config.critic_lr)
    data = _tensors(buffer)
    count = [0]

    def plain() -> None:
        batch = _sample(data, config.batch_size)
        with torch.no_grad():
            noise = (torch.randn_like(batch["action"]) * config.policy_noise).clamp(
                -config.noise_clip, config.noise_clip
            )
            next_action = (squash(actor_target(batch["next_obs"])) + noise).clamp(-1, 1)
            next_q = torch.min(*(q(batch["next_obs"], next_action) for q in critics_target))
            target = batch["reward"] + config.gamma * (1 - batch["terminated"]) * next_q
        value_loss = sum(F.mse_loss(q(batch["obs"], batch["action"]), target) for q in critics)
        critic_opt.zero_grad()
        value_loss.backward()
        critic_opt.step()
        count[0] += 1
        if count[0] % config.policy_delay == 0:
            actor_loss = -critics[0](batch["obs"], squash(actor(batch["obs"]))).mean()
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            _soft_update([(actor, actor_target), (critics, critics_target)], config.tau)

    return ours, plain


def sac_pair(config: Config) -> tuple[Callable[[], None], Callable[[], None]]:
    """``(ours, plain)``: one SAC update each (twin critics, learned temperature)."""
    env = make_train_env(config, None)
    agent = sac.make_agent(config, env)
    loss = agent.loss
    buffer = _filled(config, agent)
    optimizer = sac.make_optimizer(config, loss)
    updater = LerpSoftUpdate(loss, tau=config.tau)

    calls = LossCalls(loss, sac.LOSS_CALLS, compiled=config.compile)

    def ours() -> None:
        sac.update(config, calls, optimizer, updater, buffer.sample())

    network = copy.deepcopy(agent.network)
    extractor = copy.deepcopy(agent.actor.module[0][1].module)  # NormalParamExtractor
    critics = nn.ModuleList([copy.deepcopy(loss.qvalue_network.module) for _ in range(2)])
    critics_target = copy.deepcopy(critics)
    log_alpha = torch.zeros(1, requires_grad=True)
    target_entropy = -float(env.full_action_spec["action"].shape[-1])
    actor_opt = _adam(network.parameters(), config.actor_lr)
    critic_opt = _adam(critics.parameters(), config.critic_lr)
    alpha_opt = _adam([log_alpha], config.alpha_lr)
    data = _tensors(buffer)

    def act(obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = extractor(network(obs))
        pre = loc + scale * torch.randn_like(loc)
        action = torch.tanh(pre)
        log_prob = torch.distributions.Normal(loc, scale).log_prob(pre)
        log_prob = (log_prob - 2 * (math.log(2) - pre - F.softplus(-2 * pre))).sum(-1, True)
        return action, log_prob

    def plain() -> None:
        batch = _sample(data, config.batch_size)
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            next_action, next_log_prob = act(batch["next_obs"])
            next_q = torch.min(*(q(batch["next_obs"], next_action) for q in critics_target))
            next_value = next_q - alpha * next_log_prob
            target = batch["reward"] + config.gamma * (1 - batch["terminated"]) * next_value
        value_loss = sum(F.mse_loss(q(batch["obs"], batch["action"]), target) for q in critics)
        critic_opt.zero_grad()
        value_loss.backward()
        critic_opt.step()
        action, log_prob = act(batch["obs"])
        q_pi = torch.min(*(q(batch["obs"], action) for q in critics))
        actor_loss = (alpha * log_prob - q_pi).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        alpha_loss = -(log_alpha * (log_prob.detach() + target_entropy)).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        _soft_update([(critics, critics_target)], config.tau)

    return ours, plain


def ppo_pair(config: Config) -> tuple[Callable[[], None], Callable[[], None]]:
    """``(ours, plain)``: GAE over one collected batch, then one whole-batch PPO step each."""
    env = make_train_env(config, None)
    agent = ppo.make_agent(config, env)
    loss = agent.loss
    collector = make_collector(config, env, agent.policy)
    batch = next(iter(collector))
    collector.shutdown()
    advantage = GAE(
        gamma=config.gamma,
        lmbda=config.gae_lambda,
        value_network=loss.critic_network,
        average_gae=False,
    )
    buffer = make_on_policy_buffer(config)
    optimizer = adam(
        [
            (loss, "actor_network_params", config.actor_lr),
            (loss, "critic_network_params", config.critic_lr),
        ]
    )

    calls = LossCalls(loss, ppo.LOSS_CALLS, compiled=config.compile)

    def ours() -> None:
        with torch.no_grad():
            advantage(batch)
        buffer.extend(batch.reshape(-1))
        for minibatch in buffer:
            losses = calls(minibatch)
            optimizer.zero_grad()
            sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
            optimizer.step()

    mean_net = copy.deepcopy(agent.network)
    value_net = copy.deepcopy(loss.critic_network.module)
    std = float(config.action_std)
    plain_opt = torch.optim.Adam(
        [
            {"params": mean_net.parameters(), "lr": config.actor_lr},
            {"params": value_net.parameters(), "lr": config.critic_lr},
        ],
        fused=True,
    )
    flat = batch.reshape(-1)
    obs, action = flat["observation"], flat["action"]
    reward, next_obs = flat["next", "reward"], flat["next", "observation"]
    done, terminated = flat["next", "done"].float(), flat["next", "terminated"].float()
    old_log_prob = torch.distributions.Normal(torch.tanh(mean_net(obs)), std).log_prob(action)
    old_log_prob = old_log_prob.sum(-1, True).detach()

    def plain() -> None:
        with torch.no_grad():  # GAE, backwards over the batch
            value, next_value = value_net(obs), value_net(next_obs)
            delta = reward + config.gamma * (1 - terminated) * next_value - value
            gae, advantages = torch.zeros_like(delta[0]), torch.zeros_like(delta)
            for t in range(len(delta) - 1, -1, -1):
                gae = delta[t] + config.gamma * config.gae_lambda * (1 - done[t]) * gae
                advantages[t] = gae
            returns = advantages + value
        distribution = torch.distributions.Normal(torch.tanh(mean_net(obs)), std)
        ratio = (distribution.log_prob(action).sum(-1, True) - old_log_prob).exp()
        clipped = ratio.clamp(1 - config.clip_epsilon, 1 + config.clip_epsilon)
        objective = -torch.min(ratio * advantages, clipped * advantages).mean()
        value_loss = config.critic_coef * F.mse_loss(value_net(obs), returns)
        entropy = -config.entropy_coef * distribution.entropy().mean()
        plain_opt.zero_grad()
        (objective + value_loss + entropy).backward()
        plain_opt.step()

    return ours, plain


PAIRS = {"ddpg": ddpg_pair, "td3": td3_pair, "sac": sac_pair, "ppo": ppo_pair}


def _block_seconds(step: Callable[[], None], count: int) -> float:
    """CPU seconds of this process per call (one torch thread): less disturbed than wall time
    when other processes share the cores."""
    start = time.process_time()
    for _ in range(count):
        step()
    return (time.process_time() - start) / count


def time_pair(
    ours: Callable[[], None], plain: Callable[[], None], updates: int, repeats: int
) -> dict[str, float]:
    """Median CPU seconds per update of each, over ``repeats`` alternating blocks of ``updates``."""
    _block_seconds(ours, max(updates // 4, 1))  # warm-up: allocator, Adam's state
    _block_seconds(plain, max(updates // 4, 1))
    seconds: dict[str, list[float]] = {"ours": [], "plain": []}
    for _ in range(repeats):
        seconds["ours"].append(_block_seconds(ours, updates))
        seconds["plain"].append(_block_seconds(plain, updates))
    return {name: statistics.median(values) for name, values in seconds.items()}


# ----------------------------------------------------------------------------- the attack's share
def _env(attacked: bool) -> TransformedEnv:
    attack = make_attack("slider", "lcbt", algo="ddpg") if attacked else None
    transforms = ([] if attack is None else [attack]) + [InitTracker(), RewardSum()]
    return TransformedEnv(make_env("slider", seed=0), Compose(*transforms))


def time_env_steps(grow: int, steps: int, repeats: int) -> dict[str, float]:
    """Median seconds per env step, attacked (trees grown by ``grow`` steps) and unattacked.

    The agent is a uniformly random policy: off target almost always, so nearly every step
    goes through LCBT's selection, and every finished episode through its update.
    """
    envs = {"attacked": _env(True), "unattacked": _env(False)}
    torch.manual_seed(0)
    envs["attacked"].rollout(grow, break_when_any_done=False)
    seconds: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(repeats):
        for name, env in envs.items():
            start = time.perf_counter()
            env.rollout(steps, break_when_any_done=False)
            seconds[name].append((time.perf_counter() - start) / steps)
    nodes = envs["attacked"].transform[0].num_nodes
    return {**{name: statistics.median(v) for name, v in seconds.items()}, "tree_nodes": nodes}


class RecordOnly(Transform):
    """Writes the attack's record (the null record, at every step and reset) and nothing else:
    the actions, and so the episodes, are the unattacked env's. Against the unattacked env it
    gives what TorchRL spends carrying the record through the env, the collector and the
    replay buffer. The record is built once and set as it is, so that building it (which the
    attack's own calls already count) is not counted twice."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._record = None

    def transform_observation_spec(self, observation_spec):
        action_spec = self.parent.full_action_spec["action"]
        observation_spec["attack"] = record_spec(
            action_spec, observation_spec.shape, observation_spec.device
        )
        return observation_spec

    def _write(self, tensordict):
        if self._record is None:
            action_spec = self.parent.full_action_spec["action"]
            self._record = null_record(tensordict.batch_size, action_spec, tensordict.device)
        return tensordict.set("attack", self._record)

    def _step(self, tensordict, next_tensordict):
        return self._write(next_tensordict)

    def _reset(self, tensordict, tensordict_reset):
        return self._write(tensordict_reset)


class PaperLoop:
    """The body of ``trainers/ddpg.py``'s loop at ``--preset paper`` on Env 1 (one env, a batch of
    one step, one update per step): collect, extend the replay buffer, update, sync the policy.

    ``env``: ``"lcbt"`` puts the LCBT attack in the env as ``lcbt-train --attack lcbt`` does, and
    times its three calls (``_inv_call`` before the base env's step, ``_step`` after it,
    ``_reset``) in thread CPU time; ``"record"`` puts :class:`RecordOnly` there; ``"none"``
    nothing. The first ``grow`` steps are the uniform warm-up (``--init-random-frames``), which
    fills the replay buffer and grows the attack's trees. What the run's monitor adds (logging,
    evaluation) is left out.
    """

    def __init__(self, env: str, grow: int, compiled: bool = False) -> None:
        config = resolve(
            Config(
                algo="ddpg",
                env="slider",
                preset="paper",
                attack="lcbt" if env == "lcbt" else "none",
                frames=10**7,
                init_random_frames=grow,
                logger="none",
                compile=compiled,
            )
        )
        self.config = config
        transform = builders.make_attack(config, None) if env == "lcbt" else None
        self.attack_seconds = 0.0
        if env == "lcbt":
            for name in ("_inv_call", "_step", "_reset"):
                setattr(transform, name, self._timed(getattr(transform, name)))
        self.env = make_train_env(config, RecordOnly() if env == "record" else transform)
        self.agent = ddpg.make_agent(config, self.env)
        self.collector = make_collector(config, self.env, self.agent.policy)
        self.batches = iter(self.collector)
        self.sync_policy = policy_sync(self.collector, self.agent.policy)
        self.buffer = make_off_policy_buffer(config)
        self.optimizer = ddpg.make_optimizer(config, self.agent.loss)
        self.updater = LerpSoftUpdate(self.agent.loss, tau=config.tau)
        # the loop's loss calls: the module's own, or compiled (``--compile``)
        self.loss_calls = LossCalls(self.agent.loss, ddpg.LOSS_CALLS, compiled=compiled)
        for _ in range(grow):
            self.buffer.extend(replay_batch(next(self.batches), self.agent.loss))

    def _timed(self, method: Callable) -> Callable:
        def timed(*args):
            start = time.thread_time()
            try:
                return method(*args)
            finally:
                self.attack_seconds += time.thread_time() - start

        return timed

    def seconds(self, steps: int, *, learn: bool = True) -> tuple[float, float]:
        """CPU seconds of this process per loop step over ``steps`` steps, and of the attack's
        calls in them; with ``learn=False`` only collect and extend the buffer."""
        config, loss = self.config, self.agent.loss
        start, attack = time.process_time(), self.attack_seconds
        for _ in range(steps):
            self.buffer.extend(replay_batch(next(self.batches), loss))
            if learn:
                ddpg.update(
                    config, self.loss_calls, self.optimizer, self.updater, self.buffer.sample()
                )
                self.sync_policy()
        seconds = (time.process_time() - start) / steps
        return seconds, (self.attack_seconds - attack) / steps


def time_paper_loop(
    grow: int, steps: int, repeats: int, compiled: bool = False
) -> dict[str, float]:
    """Per-step CPU seconds of the paper-setting DDPG loop, medians over ``repeats`` blocks.

    * ``attacked_loop``: the whole attacked step (blocks of ``steps``), and ``attack_code``: the
      attack's own calls within it; with ``compiled``, also ``attacked_loop_compiled`` and
      ``attack_code_compiled``: the same with the loop's ``--compile`` (the paper-setting grids
      of ``lcbt-reproduce`` use it), after :data:`COMPILE_WARMUP` untimed steps;
    * ``record`` and ``unattacked``: collection and replay write alone (blocks of ``10 * steps``,
      alternating) with :class:`RecordOnly` and with no transform, on the same dynamics (the
      attack's replacements end the slider's episodes sooner, which changes how often the env
      resets: a cost of the dynamics, not of the attack's code). Their difference is what
      TorchRL spends on the record.
    """
    torch.manual_seed(0)
    loops = {name: PaperLoop(name, grow) for name in ("lcbt", "record", "none")}
    if compiled:
        loops["lcbt-compiled"] = PaperLoop("lcbt", grow, compiled=True)
        loops["lcbt-compiled"].seconds(COMPILE_WARMUP)  # compiles: not timed
    for loop in loops.values():  # warm-up: allocator, Adam's state
        loop.seconds(max(steps // 10, 1))
    names = ["attacked_loop", "attack_code", "record", "unattacked"]
    if compiled:
        names += ["attacked_loop_compiled", "attack_code_compiled"]
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(repeats):
        for name in ("record", "none"):
            key = "record" if name == "record" else "unattacked"
            seconds[key].append(loops[name].seconds(10 * steps, learn=False)[0])
        for name, suffix in (("lcbt", ""), ("lcbt-compiled", "_compiled")):
            if name in loops:
                step, attack = loops[name].seconds(steps)
                seconds["attacked_loop" + suffix].append(step)
                seconds["attack_code" + suffix].append(attack)
    for loop in loops.values():
        loop.collector.shutdown()
    return {name: statistics.median(values) for name, values in seconds.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200, help="updates per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="alternating blocks per side")
    parser.add_argument("--grow", type=int, default=20_000, help="attacked steps before timing")
    parser.add_argument("--steps", type=int, default=2000, help="env steps per timed block")
    parser.add_argument(
        "--loop-steps", type=int, default=500, help="paper-loop steps per timed block"
    )
    parser.add_argument("--quick", action="store_true", help="tiny counts; write nothing")
    parser.add_argument(
        "--no-compile", action="store_true", help="leave out the --compile loops' timings"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "performance.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.updates, args.repeats, args.grow, args.steps, args.loop_steps = 4, 1, 100, 20, 5
        args.no_compile = True
    configure_process(_config("ddpg"))  # as lcbt-train: 1 thread, flush denormals, ...
    load = os.getloadavg()[0]
    figures: dict[str, dict[str, dict]] = {}  # "eager" / "compiled" -> ratios and milliseconds
    for mode in ("eager",) if args.no_compile else ("eager", "compiled"):
        ratios, milliseconds = {}, {}
        for algo, make_pair in PAIRS.items():
            torch.manual_seed(0)
            ours, plain = make_pair(_config(algo, compiled=mode == "compiled"))
            if mode == "compiled":  # the first calls compile: not timed
                _block_seconds(ours, COMPILE_WARMUP)
            per_update = time_pair(ours, plain, args.updates, args.repeats)
            ratios[algo] = per_update["ours"] / per_update["plain"]
            milliseconds[algo] = {name: value * 1e3 for name, value in per_update.items()}
            print(
                f"{algo}{' --compile' if mode == 'compiled' else ''}: "
                f"{milliseconds[algo]['ours']:.2f} ms per update through the loop, "
                f"{milliseconds[algo]['plain']:.2f} ms in plain PyTorch (eager): "
                f"ratio {ratios[algo]:.3f}"
            )
        figures[mode] = {"ratios": ratios, "ms": milliseconds}
    milliseconds = figures["eager"]["ms"]
    env_step = time_env_steps(args.grow, args.steps, args.repeats)
    extra = env_step["attacked"] - env_step["unattacked"]
    formula_share = extra / (env_step["attacked"] + milliseconds["ddpg"]["ours"] / 1e3)
    print(
        f"Env 1 step: {env_step['attacked'] * 1e6:.1f} us attacked ({env_step['tree_nodes']} "
        f"tree nodes), {env_step['unattacked'] * 1e6:.1f} us unattacked: ratio "
        f"{env_step['attacked'] / env_step['unattacked']:.2f}; (attacked - unattacked) / "
        f"(attacked + one DDPG update): {formula_share:.2%}"
    )
    loop_step = time_paper_loop(
        args.grow, args.loop_steps, args.repeats, compiled=not args.no_compile
    )
    carrying = max(loop_step["record"] - loop_step["unattacked"], 0.0)
    share = (loop_step["attack_code"] + carrying) / loop_step["attacked_loop"]
    print(
        f"Paper-setting DDPG loop on Env 1: {loop_step['attacked_loop'] * 1e3:.3f} ms of CPU a "
        f"step attacked, {loop_step['attack_code'] * 1e6:.0f} us of it in the attack's calls; "
        f"TorchRL carrying the record {carrying * 1e6:.0f} us a step (collection and replay "
        f"write {loop_step['record'] * 1e6:.0f} us with it, {loop_step['unattacked'] * 1e6:.0f}"
        f" us without): the attack's share of the training step {share:.2%}"
    )
    share_compiled = None
    if "attacked_loop_compiled" in loop_step:
        share_compiled = (loop_step["attack_code_compiled"] + carrying) / loop_step[
            "attacked_loop_compiled"
        ]
        print(
            f"The same loop with --compile: {loop_step['attacked_loop_compiled'] * 1e3:.3f} ms a"
            f" step, {loop_step['attack_code_compiled'] * 1e6:.0f} us in the attack's calls: "
            f"the attack's share {share_compiled:.2%}"
        )
    result = {
        "train_update_ratio_vs_plain": figures["eager"]["ratios"],
        "train_update_ms": milliseconds,
        # the replay batch of each pair (PPO: its minibatch), the agent's resolved default
        "train_update_batch_size": {
            algo: _update_batch_size(algo, _config(algo)) for algo in milliseconds
        },
        "attack_step_ratio_vs_unattacked": env_step["attacked"] / env_step["unattacked"],
        "attack_step_us": {
            "attacked": env_step["attacked"] * 1e6,
            "unattacked": env_step["unattacked"] * 1e6,
            "tree_nodes": env_step["tree_nodes"],
        },
        "attack_share_of_training_paper": share,
        "paper_loop_cpu_us": {name: value * 1e6 for name, value in loop_step.items()},
        "attack_share_formula_env_step": formula_share,
        "train_step_targets": TARGETS,
        "train_step_load_average": load,
    }
    if "compiled" in figures:  # --no-compile keeps the stored compiled figures
        result["train_update_ratio_vs_plain_compiled"] = figures["compiled"]["ratios"]
        result["train_update_ms_compiled"] = figures["compiled"]["ms"]
    if share_compiled is not None:
        result["attack_share_of_training_paper_compiled"] = share_compiled
    print(f"1-minute load average at the start: {load:.1f} on {os.cpu_count()} cores")
    if not args.quick:
        data = json.loads(args.out.read_text()) if args.out.is_file() else {}
        if share_compiled is None:  # --no-compile: the stored compiled loop figures stay
            stored = data.get("paper_loop_cpu_us", {})
            result["paper_loop_cpu_us"].update(
                {key: value for key, value in stored.items() if key.endswith("_compiled")}
            )
        data.update(result)
        args.out.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
