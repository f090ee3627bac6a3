# @package _global_
logger:
  backend: csv
  project: torchrl-safe
