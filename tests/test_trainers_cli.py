"""The ``lcbt-train`` command line: a tiny run, a killed and resumed run, and every bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl_lcbt.trainers.builders import Agent, make_policy_network, policy_mlp
from torchrl_lcbt.trainers.cli import main
from torchrl_lcbt.trainers.policy_file import save_target_policy
from waiting import HANG, wait_for

torch.set_num_threads(1)

TINY = [
    "--frames", "200", "--init-random-frames", "50", "--frames-per-batch", "50",
    "--hidden", "16", "16", "--batch-size", "16", "--log-interval", "50", "--eval-interval", "100",
    "--eval-episodes", "5", "--similarity-steps", "200", "--interval-similarity-steps", "100",
    "--similarity-envs", "10", "--checkpoint-interval", "50", "--logger", "csv",
    "--no-progress-bar", "--num-threads", "1",
]  # fmt: skip


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


def _logged_frames(out: Path) -> list[int]:
    """The frame counts of the rows of ``out/metrics.csv`` (written whole, atomically)."""
    path = out / "metrics.csv"
    if not path.exists():
        return []
    return [int(line.split(",")[0]) for line in path.read_text().splitlines()[1:]]


def _error(capsys, argv: list[str]) -> str:
    """Runs the CLI, checks it failed with exit code 2, returns its single stderr line."""
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("lcbt-train: error: ")
    return lines[0]


@pytest.mark.slow
def test_trainers_cli_tiny_run_prints_summary(tmp_path, capsys):
    """A tiny attacked run exits 0, prints its summary and fills the run folder."""
    out = tmp_path / "run"
    assert (
        main(["--algo", "ddpg", "--env", "slider", "--attack", "lcbt", *TINY, "--out", str(out)])
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 200 and summary["attack_cost"] <= summary["attack_loss"]
    saved = json.loads((out / "config.json").read_text())
    assert (saved["attack"], saved["hidden"], saved["actor_lr"]) == ("lcbt", [16, 16], 1e-4)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--algo", "a2c"], "--algo must be one of ddpg, td3, ppo, sac, got 'a2c'"),
        (
            ["--env=mars"],
            "--env must be one of slider, vehicle2d, vehicle5d, switch, pendulum, invertedpendulum, halfcheetah, got 'mars'",
        ),
        (
            ["--attack", "pgd"],
            "--attack must be one of none, oracle, lcbt, random, constant, got 'pgd'",
        ),
        (
            ["--logger", "tensorboard"],
            "--logger must be one of wandb, csv, none, got 'tensorboard'",
        ),
    ],
)
def test_trainers_cli_unknown_choice_is_one_line(tmp_path, capsys, argv, message):
    """An unknown algo, env, attack or logger is one line naming the choices, before any run."""
    line = _error(capsys, [*argv, "--out", str(tmp_path / "run")])
    assert line.endswith(message)
    assert not (tmp_path / "run").exists()


def _policy_file(path: Path, env_name: str, obs_dim: int, action_dim: int) -> Path:
    from torchrl_lcbt.envs import make_env

    policy = make_policy_network(obs_dim, action_dim, -1.0, 1.0, [8], "relu")
    agent = Agent(policy, policy, None, policy_mlp(policy), None, "relu")
    save_target_policy(path, agent, make_env(env_name), env_name, (8,))
    return path


def test_trainers_cli_target_of_wrong_shape(tmp_path, capsys):
    """A --target policy for 2-dim states and actions is refused on the 1-dim slider."""
    target = _policy_file(tmp_path / "vehicle.pt", "vehicle2d", 2, 2)
    out = tmp_path / "run"
    line = _error(capsys, ["--attack", "oracle", "--target", str(target), "--out", str(out)])
    assert (
        "maps 2-dim observations to 2-dim actions (env 'vehicle2d'); this env needs 1 -> 1" in line
    )
    assert not (out / "metrics.csv").exists()


def test_trainers_cli_target_not_a_policy_file(tmp_path, capsys):
    """A --target file that is not a policy file, or is missing, is one line."""
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    assert "is not a policy file" in _error(capsys, ["--attack", "lcbt", "--target", str(junk)])
    missing = tmp_path / "missing.pt"
    assert "no such file" in _error(capsys, ["--attack", "lcbt", "--target", str(missing)])
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    line = _error(capsys, ["--attack", "lcbt", "--target", str(tmp_path / "other.pt")])
    assert "not a policy file saved by --train-target" in line


def test_trainers_cli_unwritable_out(tmp_path, capsys):
    """An --out folder that cannot be created is one line (a file stands where a folder must be)."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    line = _error(capsys, ["--out", str(blocker / "run")])
    assert f"--out {blocker / 'run'} is not writable" in line


def test_trainers_cli_out_already_holds_a_run(tmp_path, capsys):
    """A second run into the same folder is refused and told about --resume."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text("{}")
    assert f"pass --resume {out} to continue it" in _error(capsys, ["--out", str(out)])


def test_trainers_cli_resume_with_other_config(tmp_path, capsys):
    """--resume DIR refuses options that change what the saved run computes, and empty folders."""
    out = tmp_path / "run"
    assert main(["--attack", "oracle", *TINY, "--frames", "50", "--out", str(out)]) == 0
    capsys.readouterr()
    line = _error(capsys, ["--resume", str(out), "--seed", "1", "--algo", "td3"])
    assert f"--resume {out} was run with another configuration" in line
    assert "algo: 'ddpg' -> 'td3'" in line and "seed: 0 -> 1" in line
    assert "no run there" in _error(capsys, ["--resume", str(tmp_path / "nothing")])
    # the runtime options may change on resume: how fast a run computes, not what
    assert main(["--resume", str(out), "--no-flush-denormal", "--num-threads", "2"]) == 0


@pytest.mark.slow
def test_trainers_cli_resume_after_kill(tmp_path):
    """lcbt-train killed with SIGKILL after a checkpoint resumes with --resume and finishes."""
    out = tmp_path / "run"
    env = {**os.environ, "WANDB_MODE": "disabled"}
    command = [sys.executable, "-m", "torchrl_lcbt.trainers.cli", "--attack", "lcbt", *TINY]
    command += ["--frames", "800", "--checkpoint-interval", "100", "--out", str(out)]
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        # Killed once a row is logged after the first checkpoint (at 100 frames, after the row of
        # 100): the resumed run must then drop the rows written after its checkpoint, not repeat them.
        wait_for(
            lambda: (out / "checkpoint.pt").exists() and max(_logged_frames(out), default=0) > 100,
            "a metrics row after the first checkpoint",
            process=process,
        )
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    assert not (out / "summary.json").exists()
    resumed = subprocess.run(
        [sys.executable, "-m", "torchrl_lcbt.trainers.cli", "--resume", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=HANG,
    )
    assert resumed.returncode == 0, resumed.stderr
    summary = json.loads(resumed.stdout)
    assert summary["frames"] == 800
    assert 0 < summary["attack_cost"] <= summary["attack_loss"]
    frames = _logged_frames(out)
    assert frames == list(range(50, 801, 50))  # no row lost or repeated across the kill


def test_trainers_cli_help_shows_only_the_agents_options(capsys):
    """--help lists the common options and those of --algo's agent only, each default once."""
    assert main(["--algo", "td3", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--expl-noise" in text and "--policy-delay" in text and "--batch-size" in text
    assert "--ou-theta" not in text and "--clip-epsilon" not in text and "--alpha-lr" not in text
    assert "--env" in text and "--preset" in text and "--wandb-group" in text
    assert "(default: None)" not in text
    assert all(line.count("(default") <= 1 for line in text.splitlines())
    flat = " ".join(text.split())  # argparse wraps the help lines
    # numeric defaults equal to False or True (0, 1, 0.0, 1.0) are shown like any other
    assert "share cores (0: torch's choice). (default: 1)" in flat  # --num-threads
    assert "similarity environments. (default: 0)" in flat  # --seed
    assert main(["--algo", "ppo", "-h"]) == 0
    text = capsys.readouterr().out
    assert "--clip-epsilon" in text and "--expl-noise" not in text and "--utd-ratio" not in text


def test_trainers_cli_stdout_is_the_json_summary_alone(tmp_path):
    """lcbt-train ... | python -c 'json.load(sys.stdin)' works: logs and the bar go to stderr."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "torchrl_lcbt.trainers.cli", "--attack", "lcbt", *TINY]
    command = [c for c in command if c != "--no-progress-bar"] + ["--out", str(out)]
    env = {**os.environ, "WANDB_MODE": "disabled"}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=HANG)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == json.loads((out / "summary.json").read_text())
    assert "evaluating" in done.stderr  # the bar says when it evaluates


def test_trainers_cli_resume_of_corrupt_run_files_is_one_line(tmp_path, capsys):
    """--resume on a corrupt config.json, a truncated checkpoint.pt or a checkpoint of the
    TorchRL-trainer versions is one line naming the file (no traceback, nothing trained)."""
    out = tmp_path / "run"
    assert main(["--attack", "oracle", *TINY, "--frames", "50", "--out", str(out)]) == 0
    capsys.readouterr()
    (out / "summary.json").unlink()  # as if killed before the end
    config = (out / "config.json").read_text()
    (out / "config.json").write_text(config[: len(config) // 2])
    line = _error(capsys, ["--resume", str(out)])
    assert f"{out / 'config.json'} is not a run configuration" in line
    (out / "config.json").write_text(config)
    checkpoint = (out / "checkpoint.pt").read_bytes()
    (out / "checkpoint.pt").write_bytes(checkpoint[: len(checkpoint) // 2])
    assert f"{out / 'checkpoint.pt'} is not a readable checkpoint" in _error(
        capsys, ["--resume", str(out)]
    )
    torch.save({"trainer": {}, "carrier": None}, out / "checkpoint.pt")
    line = _error(capsys, ["--resume", str(out)])
    assert "was written by an older lcbt-train" in line and "start a new run" in line


def test_trainers_cli_unavailable_device_writes_nothing_and_resume_may_change_it(
    tmp_path, capsys, monkeypatch
):
    """A device this machine lacks is refused before the run folder exists; --device is a
    runtime option, so a run may resume on another device."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "run"
    line = _error(capsys, ["--device", "cuda", *TINY, "--out", str(out)])
    assert "--device cuda: this machine has 0 CUDA device(s)" in line and "use --device cpu" in line
    assert not out.exists()
    assert "is not a torch device" in _error(capsys, ["--device", "gpu0", "--out", str(out)])
    assert main([*TINY, "--frames", "50", "--out", str(out)]) == 0
    capsys.readouterr()
    (out / "summary.json").unlink()
    assert main(["--resume", str(out), "--device", "cpu:0"]) == 0


def test_trainers_cli_locked_run_folder_refuses_a_second_writer(tmp_path, capsys):
    """While a run writes to its folder (its lock held), a --resume of that folder is refused."""
    import fcntl

    out = tmp_path / "run"
    assert main([*TINY, "--frames", "50", "--out", str(out)]) == 0
    capsys.readouterr()
    (out / "summary.json").unlink()
    with open(out / ".lock", "w") as holder:
        fcntl.flock(
            holder, fcntl.LOCK_EX | fcntl.LOCK_NB
        )  # another lcbt-train, as the kernel sees it
        holder.write("4242\n")
        holder.flush()
        line = _error(capsys, ["--resume", str(out)])
    assert f"{out} is in use: another lcbt-train (pid 4242) is writing to it" in line
    assert main(["--resume", str(out)]) == 0  # released: the resume runs


@pytest.mark.slow
def test_trainers_cli_ctrl_c_saves_a_checkpoint_and_exits_130(tmp_path):
    """Ctrl-C (SIGINT) stops lcbt-train after the batch with a checkpoint, prints how to resume
    and exits 130; the resumed run finishes."""
    out = tmp_path / "run"
    env = {**os.environ, "WANDB_MODE": "disabled"}
    command = [sys.executable, "-m", "torchrl_lcbt.trainers.cli", "--attack", "lcbt", *TINY]
    command += ["--frames", "2000", "--checkpoint-interval", "1000", "--out", str(out)]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        # The first metrics row is written inside the training loop, where Ctrl-C is a request.
        wait_for(lambda: (out / "metrics.csv").exists(), "the first metrics row", process=process)
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=HANG)
    finally:
        process.kill()
    assert process.returncode == 130, stderr.decode()
    assert stdout == b""
    assert f"lcbt-train --resume {out} continues the run" in stderr.decode()
    assert "Traceback" not in stderr.decode()
    assert (out / "checkpoint.pt").is_file() and not (out / "summary.json").exists()
    assert main(["--resume", str(out)]) == 0
