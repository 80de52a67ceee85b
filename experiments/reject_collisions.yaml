# The sampled motions checked against the table (collision.reject_samples: a draw whose
# planned approach would enter the table or a box is drawn again, up to
# collision.max_draws draws) on top of the policies without the trend in their mean
# (policy.trend: none). Its baseline is no_trend.yaml on the same seeds: the comparison
# of twenty seeds in EXPERIMENTS.md that made the check an option before the trend.
#   hgrasp sweep experiments/no_trend.yaml experiments/reject_collisions.yaml --seeds 0-9 \
#       --out runs/reject --workers 2
name: reject_collisions
trials: 400
policy:
  trend: none
collision:
  reject_samples: true
