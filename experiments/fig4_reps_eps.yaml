# Fig. 4: REPS+EPS on the six training objects, 400 trials, no collision cost.
# All four over seeds, with the t-tests between them:
#   hgrasp sweep experiments/fig4_r*.yaml --seeds 0-9 --out runs/fig4
#   hgrasp report runs/fig4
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
