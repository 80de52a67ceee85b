# Beyond the paper: REPS+UCB among boxes placed near the object (env.obstacles), without
# the collision cost: the baseline of clutter_reps_ucb_coll.yaml.
name: REPS+UCB (clutter)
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
