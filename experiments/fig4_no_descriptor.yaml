# Fig. 4(b) without the cloud descriptor: the defaults with s = eq. 9's contact features alone
# (the paired comparison in EXPERIMENTS.md, "The object's height in the context").
# hgrasp sweep experiments/default.yaml experiments/fig4_no_descriptor.yaml --seeds 0-9 \
#     --out runs/fig4 --workers 2
name: no-descriptor
perception:
  descriptors: []
