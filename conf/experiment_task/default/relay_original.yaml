# @package _global_
defaults:
  - relay
