# Fig. 5 baseline: REPS+UCB in the scenes with obstacles, without the collision cost.
name: REPS+UCB
trials: 400
policy:
  method: reps
acquisition:
  name: ucb
collision:
  enabled: false
env:
  objects: training
  obstacles: true
