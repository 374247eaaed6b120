"""Training pipelines: ``lcbt-train`` (DDPG, TD3, PPO) and ``lcbt-reproduce`` (the paper's grids).

Installed as ``torchrl_lcbt.trainers`` from the repository's ``trainers/`` folder; needs the
``[train]`` extra (wandb, matplotlib, tyro, tqdm).
"""
