# The main job: `hgrasp learn` with no --config runs exactly this (REPS + UCB, the six
# training objects of Fig. 3, 400 trials). Every key is listed with its default; see
# hgrasp_torch/learning/config.py for what each means.
name: default
seed: 0
trials: 400
threads: 1
policy:
  method: reps          # reps | rwr
  kl_bound: 0.3         # REPS epsilon (Osa's code)
  window: 40            # K: last rollouts per grasp type in each update
  rwr_temperature: 10.0
  ridge: 0.001
  covariance_blend: 0.5
  num_features: 12
  feature_bandwidth: 1.0
  init_std: 0.01        # initial exploration (m) on x_grasp, x_via
  init_std_rotation: 0.02
  min_std: 0.001
  prior_weight: 5.0     # pull of each mean update towards the previous policy
  trend: descriptors    # a linear trend in the shape descriptors (none: eq. 22 alone)
  model_samples: 0      # draws per window rollout scored by the return GP for the mean (0: the window alone)
acquisition:
  name: ucb             # ucb | epsilon_greedy | ei | logei | pi | a BoTorch analytic class
  beta: 0.5
  epsilon: 0.05         # epsilon-greedy (the paper's value)
  variance: return      # return | expectation (the spread UCB adds)
collision:
  enabled: false        # subtract weight * c_obs from the acquisition (eq. 23)
  weight: 10000.0       # c_obs is in m^2 summed over body points: a table graze ~7e-5
  margin: 0.005         # epsilon of eq. 25 (m)
  against: [table, object, boxes]   # the object is its observed point cloud
  table_height: 0.0
  body: auto            # auto (= hand) | hand (rigid hand, no IK) | full (arm + hand, IK)
  reduction: sum        # sum | mean over body points (eq. 24)
  record: true          # store every candidate's cost and clearance, used or not
  reject_samples: true  # redraw a sampled theta whose approach would enter the table or a box
  max_draws: 8
perception:
  num_candidates: 5     # per grasp type
  frame: object         # object | translation | yaw (frame of policies and GPs)
  fingers: [thumb, index]
  patch_radius: 0.012   # contact patch radius (m)
  contact_snap: 0.04    # unseen contacts move to the nearest observed point within this (m)
  descriptors: [height] # the cloud's top above the table, appended to s ([]: eq. 9 alone)
gp:
  ard: false
  mean: zero            # zero (raw returns) | constant (learned)
  input_scale: physical # physical | data (unit cube of the training data)
  position_scale: 0.01  # m per unit (physical)
  direction_scale: 0.1  # unit-vector change per unit (physical)
  descriptor_scale: 0.02 # m per unit of a descriptor (physical)
  inducing_points: 0    # m: above 2 m points a type's decisions go sparse (0: exact)
env:
  objects: training     # training | unseen | [list of URDF or mesh paths]
  obstacles: false
  num_obstacles: 2
  robot: ""
  gui: false
  time_step: 0.0
demos:
  per_type: 12
  successful_only: true
  candidates: 10        # Algorithm 1 candidates on each demonstration's own cloud
record:
  rerun: true
  trace: true
  trace_stride: 1
  segment_trials: 500   # trials per recording segment RUN/run.K.rrd (memory; review only)
  checkpoint_every: 10  # the learner continues from a checkpoint after every 10th trial
eval:
  objects: unseen
  poses: 5
diagnostic:
  own_type_given: false # true only to measure the lower level (experiments/own_type_given.yaml)
parallel:
  trials: 1             # rollouts a round (q > 1: q simulators at once, see config.py)
  backend: process      # process | ray
evaluator:
  judge: physics        # physics (eq. 27) | sim | human: a yes / no judge's return
  success_return: 1.0   # the return of a grasp judged successful (0 when not)
