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
  # eq. 24 weights penetration by body-point speed, and the approach ends slowly, so the raw
  # cost of a grasp that ends 1.5 cm inside an obstacle is ~1e-4 per body point: sum over the
  # body points and weight it to the scale of R (~2-4). Not tuned beyond that estimate.
  weight: 100.0
  reduction: sum
  margin: 0.02
env:
  objects: training
  obstacles: true
