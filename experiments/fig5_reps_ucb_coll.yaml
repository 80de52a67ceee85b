# Fig. 5: REPS+UCB+COLL on Fig. 4's scenes (the six training objects on the bare table):
# the collision cost of eq. 23-25 against the table and the observed object subtracted from
# the acquisition. Its baseline is fig4_reps_ucb.yaml, the same configuration without the
# cost; runs of one seed share their demonstrations and scenes.
#   hgrasp sweep experiments/fig5_reps_ucb_coll.yaml --seeds 0-9 --out runs/fig5
name: REPS+UCB+COLL
trials: 400
policy:
  method: reps
acquisition:
  name: ucb
collision:
  enabled: true
env:
  objects: training
