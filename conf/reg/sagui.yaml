# @package _global_
# eq 5.6 with the KL weight tied to the student's safety weight omega (SAGUI).
reg:
  name: sagui
  kl_weight: null
