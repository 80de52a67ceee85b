# Beyond the paper: REPS+EPS+COLL among boxes placed near the object (env.obstacles), with
# the collision cost against the boxes, the table and the observed object. Compare with
# clutter_reps_eps.yaml (the same scenes, no cost). The boxes' placement is not calibrated
# yet: the scripted demonstrations, recorded among them, often fail (see EXPERIMENTS.md).
name: REPS+EPS+COLL (clutter)
trials: 400
policy:
  method: reps
acquisition:
  name: epsilon_greedy
collision:
  enabled: true
env:
  objects: training
  obstacles: true
