# The lower level's ceiling: the defaults, with the upper level told each object's own
# grasp type (it chooses among that type's candidates only). Not learning the selection:
# it measures how well each grasp type's policy grasps its own objects (EXPERIMENTS.md).
#   hgrasp sweep experiments/own_type_given.yaml --seeds 0-9 --trials 200 \
#       --out runs/own_type_given --workers 2
name: own_type_given
trials: 200
diagnostic:
  own_type_given: true
