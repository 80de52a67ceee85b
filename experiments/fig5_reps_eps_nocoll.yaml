# Fig. 5 baseline: REPS+EPS in the scenes with obstacles, without the collision cost.
name: REPS+EPS
trials: 400
policy:
  method: reps
acquisition:
  name: epsilon_greedy
collision:
  enabled: false
env:
  objects: training
  obstacles: true
