# Beyond the paper: REPS+EPS among boxes placed near the object (env.obstacles), without
# the collision cost: the baseline of clutter_reps_eps_coll.yaml.
name: REPS+EPS (clutter)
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
