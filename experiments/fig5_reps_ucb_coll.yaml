# Fig. 5: REPS+UCB+COLL: obstacles near the object and the CHOMP collision cost in the
# upper-level policy (eq. 23). Compare with fig5_reps_ucb_nocoll.yaml (same scenes, no cost).
name: REPS+UCB+COLL
trials: 400
policy:
  method: reps
acquisition:
  name: ucb
collision:
  enabled: true
  weight: 1.0
  margin: 0.02
env:
  objects: training
  obstacles: true
