# @package _global_
defaults:
  - direct
