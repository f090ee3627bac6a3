# @package _global_
# Algorithm 6: the student acts until the episode's first cost > 0, then the guide until the end.
# Two buffers (half the replay size each); every batch is 75 % student, 25 % guide samples.
sampling:
  mode: control_switch
  ratio_clip: [0.1, 2.0]     # [I_l, I_u] of eq 5.8
  ratio_in_square: false     # true: the published ((target - Q) * rho)^2 critic errors (default: rho * error^2)
  student_fraction: 0.75     # P_D° (section 5.4.1)
  require_both: false        # false: sample what the buffers hold (in proportion) until both hold a batch;
                             # true (published): updates wait until both hold a batch (a student paying no cost never trains)
