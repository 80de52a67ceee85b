# The defaults with every sampled motion executed, as in the paper: the lower level does not
# check its sampled theta against the table before it runs (collision.reject_samples).
# The paired baseline of default.yaml in EXPERIMENTS.md (Fig. 4(b)).
#   hgrasp sweep experiments/default.yaml experiments/no_reject.yaml --seeds 0-9 \
#       --out runs/fig4 --workers 2
name: no_reject
trials: 400
collision:
  reject_samples: false
