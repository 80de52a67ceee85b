# The defaults without the linear trend in the lower-level policies' mean (policy.trend):
# theta depends on the context through eq. 22's squared-exponential features and a bias
# alone, as in the paper. The paired baseline of default.yaml in EXPERIMENTS.md, for
# learning (Fig. 4(b)) and for transfer (Table 1).
#   hgrasp sweep experiments/default.yaml experiments/no_trend.yaml --seeds 0-9 \
#       --out runs/fig4 --workers 2
name: no-trend
trials: 400
policy:
  trend: none
