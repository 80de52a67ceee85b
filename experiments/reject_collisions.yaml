# The defaults with the lower level's sampled motions checked against the table before they
# run: a draw whose planned approach would enter the table (or a box) is drawn again
# (collision.reject_samples, up to collision.max_draws draws). Beyond the paper, which
# executes every sample. Its baseline is default.yaml on the same seeds.
#   hgrasp sweep experiments/reject_collisions.yaml --seeds 0-9 --out runs/reject
name: reject_collisions
trials: 400
collision:
  reject_samples: true
