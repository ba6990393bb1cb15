# @package _global_
# Tetherball with a weak imitation start: the game of task=tetherball, but the start controller is
# regressed on 4 demonstrations instead of 20, so that it returns at most half of the turns
# (docs/method.md, "Defaults") and learning, not imitation, has to do the work.
defaults:
  - tetherball
  - _self_

task:
  demonstrations: 4
