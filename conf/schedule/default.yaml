# @package _global_
# The published update schedule: every 100 env steps, 100 gradient steps.
schedule:
  frames_per_batch: 100        # env steps collected between update phases (all worlds together)
  updates_per_batch: 100       # gradient steps after each collected batch
  batch_size: 256
  buffer_size: 1000000
  init_random_frames: 500      # uniform-random warm-up steps
  update_after: 500            # first update once this many frames were collected
  log_every: 1000              # frames between log rows
  eval_every: 10000            # frames between periodic evaluations (0: only the final one)
  eval_episodes_during_training: 10
  checkpoint_every: 5000       # frames between checkpoints (0: only at the end)
