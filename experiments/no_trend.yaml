# The defaults before the linear trend in the lower-level policies' mean (policy.trend) and
# before the sampled motions were checked against the table (collision.reject_samples):
# theta depends on the context through eq. 22's squared-exponential features and a bias
# alone, as in the paper, and every sample runs. The paired baseline of the trend in
# EXPERIMENTS.md, for learning (Fig. 4(b)) and for transfer (Table 1).
#   hgrasp sweep experiments/no_reject.yaml experiments/no_trend.yaml --seeds 0-9 \
#       --out runs/fig4 --workers 2
name: no-trend
trials: 400
policy:
  trend: none
collision:
  reject_samples: false
