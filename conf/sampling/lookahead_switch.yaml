# @package _global_
# NOT the text's Algorithm 6 (that is control_switch): before the student's action is executed, the guide's cost
# critic judges it, Q^c_guide(Xi(s), a_student); above `threshold` the guide acts instead. Algorithm 6 switches on
# the step after the first cost, i.e. once inside the hazard, too late for d = 5 on sagui_static. Needs a guide
# policy.pt saved with its cost critic (recipes/sagui.py stage=guide). Two buffers and eq 5.8 as control_switch.
sampling:
  mode: lookahead_switch
  ratio_clip: [0.1, 2.0]     # [I_l, I_u] of eq 5.8
  ratio_in_square: false     # true: the published ((target - Q) * rho)^2 critic errors (default: rho * error^2)
  student_fraction: 0.75     # P_D° (section 5.4.1)
  require_both: false        # as control_switch: sample what the buffers hold until both hold a batch
  threshold: null            # the guide acts when Q^c_guide(Xi(s), a_student) > threshold; null: threshold_fraction x d̄
  # 0.2: with Table 5.1's certified 300 000-frame guides and untrained students on sagui_static (60 pi_b episodes
  # per rule, benchmarks/sagui_switch_probe.py) 1.0 x d̄ let 4/60 episodes exceed d (mean cost 5.98), 0.4 x 1/60
  # (1.77), 0.2 x and 0.1 x 0/60 (0.00); a lower threshold hands more steps to the guide
  threshold_fraction: 0.2
  return_control: after_k    # never (guide until the episode ends) | after_k | immediately
  safe_steps: 10             # after_k: control returns after this many consecutive proposals judged safe
  # > 0: each proposal judged unsafe adds this to the learner's copy of the step's cost (EGPO's intervention cost,
  # torchrl_safe.transforms.InterventionCost): without it the blocked student sees no cost, its omega and with it the KL
  # weight w = omega of eq 5.6 fall to 0 (measured on sagui_static); 0: off. Reported costs stay the env's.
  intervention_cost: 0.0
  # > 0: where a proposal was blocked, the student's cost critic is lifted to at least the guide's judgement of it,
  # Q^c_guide(Xi(s), a_student) (DistillationLoss.proposal_cost_weight, a one-sided squared error): the blocked student
  # never sees what its proposal would have cost. Pair with algo.safety_actions=policy (eq 3.14 at pi°'s actions: the
  # buffer holds the guide's at those states). 0: off.
  proposal_cost_weight: 0.0
