# Fig. 5: REPS+EPS+COLL on Fig. 4's scenes (the six training objects on the bare table):
# the collision cost of eq. 23-25 against the table and the observed object subtracted from
# the acquisition. Its baseline is fig4_reps_eps.yaml, the same configuration without the
# cost; runs of one seed share their demonstrations and scenes.
#   hgrasp sweep experiments/fig5_reps_eps_coll.yaml --seeds 0-9 --out runs/fig5
name: REPS+EPS+COLL
trials: 400
policy:
  method: reps
acquisition:
  name: epsilon_greedy
collision:
  enabled: true
env:
  objects: training
