# Beyond the paper: REPS+EPS+COLL among boxes placed near the object (env.obstacles), with
# the collision cost against the boxes, the table and the observed object. Compare with
# clutter_reps_eps.yaml (the same scenes, no cost). Every approach of a grasp type comes
# from one side, so a box blocks all of a type's candidates or none and the cost has no free
# candidate of the right type to move to (EXPERIMENTS.md, Fig. 5, "Among boxes";
# experiments/clutter_check.py measures it on a trained run).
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
