# @package _global_
defaults:
  - /env/direct_original@_global_
