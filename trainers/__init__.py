"""Training pipelines: ``lcbt-train`` (DDPG, TD3, PPO, SAC: one loop each) and ``lcbt-reproduce`` (the paper's grids).

Installed as ``torchrl_lcbt.trainers`` from the repository's ``trainers/`` folder; needs the
``[train]`` extra (wandb, matplotlib, tqdm).
"""
