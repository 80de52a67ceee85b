# Fig. 4: REPS+EPS on the six training objects, 400 trials, no collision cost.
# Run over seeds: for s in 0 1 2 3 4; do hgrasp learn --config experiments/fig4_reps_eps.yaml --seed $s --out runs/fig4_reps_eps_s$s; done
# then: hgrasp report runs/fig4_*_s0 --out runs/fig4_report
name: REPS+EPS
trials: 400
policy:
  method: reps
acquisition:
  name: epsilon_greedy
  beta: 0.5
  epsilon: 0.05
collision:
  enabled: false
env:
  objects: training
