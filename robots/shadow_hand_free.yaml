# The Shadow Dexterous Hand alone (deformable-gym assets), no arm: the root link rh_forearm is
# a free base that the simulation moves with a constraint (fast experiments; hands without
# arms). Same tool frame, fingers and body points as robots/iiwa_shadow.yaml.
name: shadow_hand_free

# Initial pose of the root link's URDF frame (rh_forearm) in the world: 0.5 m above the table
# at (0.6, 0), fingers pointing up. The simulation moves the base; kinematics take a base pose.
base:
  position: [0.6, 0.0, 0.5]
  quaternion: [1.0, 0.0, 0.0, 0.0]
  fixed: false

hand:
  urdf: deformable_gym://assets/robots/urdf/shadow_hand.urdf
  root_link: rh_forearm
  # Rest posture (rad); joints not listed rest at 0.
  rest: {}

# The frame theta = [x_grasp, x_via, q_grasp] refers to.
tool:
  link: rh_palm
  # Origin on the palm's inner surface, between the knuckles and the wrist.
  position: [0.0, -0.015, 0.06]
  # Rotation (palm frame -> tool frame) with columns x_tool = +z_palm, y_tool = -x_palm,
  # z_tool = -y_palm.
  quaternion: [0.5, 0.5, -0.5, 0.5]
  axes: "z out of the palm (the direction the palm faces), x towards the fingers (along the palm), y = z cross x (towards the little finger; the thumb sits on the -y side)"

fingers:
  thumb:
    tip: rh_thtip
    links: [rh_thproximal, rh_thhub, rh_thmiddle, rh_thdistal, rh_thtip]
  index:
    tip: rh_fftip
    links: [rh_ffproximal, rh_ffmiddle, rh_ffdistal, rh_fftip]
  middle:
    tip: rh_mftip
    links: [rh_mfproximal, rh_mfmiddle, rh_mfdistal, rh_mftip]
  ring:
    tip: rh_rftip
    links: [rh_rfproximal, rh_rfmiddle, rh_rfdistal, rh_rftip]
  little:
    tip: rh_lftip
    links: [rh_lfproximal, rh_lfmiddle, rh_lfdistal, rh_lftip]

palm_links: [rh_palm, rh_lfmetacarpal]

# Collisions of these links with table, objects and obstacles are switched off in simulation
# (the forearm's 15.5 x 15.5 x 23 cm mesh otherwise hits first).
collision_filtered_links: [rh_forearm, rh_wrist]

# Per-hand grasp file (finger synergies per grasp type); owned by the simulation.
grasps: grasps/shadow_hand.yaml

# Body points for the collision cost: link -> list of [x, y, z] or [x, y, z, radius] in the
# link's frame (m). The cost uses d(x) - radius as the signed distance of a point.
body_points:
  rh_forearm: [[0.0, 0.0, 0.05, 0.06], [0.0, 0.0, 0.12, 0.06], [0.0, -0.01, 0.19, 0.04]]
  rh_wrist: [[0.0, 0.0, 0.015, 0.02]]
  rh_palm: [[-0.025, 0.0, 0.02, 0.012], [0.01, 0.0, 0.02, 0.012], [0.035, 0.0, 0.02, 0.012],
            [-0.025, 0.0, 0.05, 0.012], [0.01, 0.0, 0.05, 0.012], [0.035, 0.0, 0.05, 0.012],
            [-0.025, 0.0, 0.08, 0.012], [0.01, 0.0, 0.08, 0.012], [0.035, 0.0, 0.08, 0.012]]
  rh_ffproximal: [[0.0, 0.0, 0.01, 0.01], [0.0, 0.0, 0.035, 0.01]]
  rh_ffmiddle: [[0.0, 0.0, 0.0125, 0.009]]
  rh_ffdistal: [[0.0, 0.0, 0.012, 0.008]]
  rh_fftip: [[0.0, 0.0, 0.0, 0.006]]
  rh_mfproximal: [[0.0, 0.0, 0.01, 0.01], [0.0, 0.0, 0.035, 0.01]]
  rh_mfmiddle: [[0.0, 0.0, 0.0125, 0.009]]
  rh_mfdistal: [[0.0, 0.0, 0.012, 0.008]]
  rh_mftip: [[0.0, 0.0, 0.0, 0.006]]
  rh_rfproximal: [[0.0, 0.0, 0.01, 0.01], [0.0, 0.0, 0.035, 0.01]]
  rh_rfmiddle: [[0.0, 0.0, 0.0125, 0.009]]
  rh_rfdistal: [[0.0, 0.0, 0.012, 0.008]]
  rh_rftip: [[0.0, 0.0, 0.0, 0.006]]
  rh_lfproximal: [[0.0, 0.0, 0.01, 0.01], [0.0, 0.0, 0.035, 0.01]]
  rh_lfmiddle: [[0.0, 0.0, 0.0125, 0.009]]
  rh_lfdistal: [[0.0, 0.0, 0.012, 0.008]]
  rh_lftip: [[0.0, 0.0, 0.0, 0.006]]
  rh_thproximal: [[0.0, 0.0, 0.019, 0.011]]
  rh_thmiddle: [[0.0, 0.0, 0.016, 0.01]]
  rh_thdistal: [[0.0, 0.0, 0.012, 0.009]]
  rh_thtip: [[0.0, 0.0, 0.0, 0.006]]
