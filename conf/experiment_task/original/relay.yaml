# @package _global_
defaults:
  - /env/relay_original@_global_
