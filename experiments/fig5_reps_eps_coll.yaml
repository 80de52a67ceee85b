# Fig. 5: REPS+EPS+COLL: obstacles near the object and the CHOMP collision cost in the
# upper-level policy (eq. 23). Compare with fig5_reps_eps_nocoll.yaml (same scenes, no cost).
name: REPS+EPS+COLL
trials: 400
policy:
  method: reps
acquisition:
  name: epsilon_greedy
collision:
  enabled: true
  weight: 1.0
  margin: 0.02
env:
  objects: training
  obstacles: true
