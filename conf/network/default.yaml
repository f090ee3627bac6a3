# @package _global_
network:
  hidden_sizes: [256, 256]   # published: 2x256 ReLU MLPs for every network
  activation: relu
