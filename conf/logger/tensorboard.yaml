# @package _global_
logger:
  backend: tensorboard
  project: torchrl-safe
