# @package _global_
logger:
  backend: wandb
  project: torchrl-safe
