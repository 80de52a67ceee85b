# Table 1: learn on the six training objects (REPS+UCB, 400 trials), then evaluate the
# learned policy on the ten unseen objects at 5 poses each, without learning:
#   hgrasp learn --config experiments/table1_eval.yaml --out runs/table1
#   hgrasp eval runs/table1            # uses eval.objects / eval.poses below
name: table1
trials: 400
policy:
  method: reps
acquisition:
  name: ucb
env:
  objects: training
eval:
  objects: unseen
  poses: 5
