# @package _global_
# Relay navigation as the authors' code runs it: CATCH far from the supply hovers, there is no
# arena boundary, and the published evaluation used a 200-step horizon.
defaults:
  - relay
env:
  preset: relay_original
  catch_far_hovers: true
  out_of_bounds_terminates: false
  eval_max_steps: 200
