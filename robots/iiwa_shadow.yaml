# KUKA iiwa 14 (pybullet_data) carrying the Shadow Dexterous Hand (deformable-gym assets).
# World: z up, table top at z = 0; objects stand about 0.55-0.65 m in front of the base (+x).
# See robots/README.md for every key.
name: iiwa_shadow

arm:
  urdf: pybullet_data://kuka_iiwa/model.urdf
  base_link: lbr_iiwa_link_0
  flange_link: lbr_iiwa_link_7
  joints: [lbr_iiwa_joint_1, lbr_iiwa_joint_2, lbr_iiwa_joint_3, lbr_iiwa_joint_4,
           lbr_iiwa_joint_5, lbr_iiwa_joint_6, lbr_iiwa_joint_7]
  # Home: tool frame 0.35 m above the table at (0.55, 0), palm down, fingers towards +y.
  home: [-0.803, 0.73, 0.412, -1.117, 0.599, 1.778, -0.433]
  # Rest pose the IK's null-space term pulls towards: palm down at (0.6, 0, 0.12), fingers
  # towards +y (palm-down grasps reach fingers-towards +-y and the diagonals in front of the
  # base, not fingers pointing straight away from or towards the base).
  rest: [-0.724, 1.077, 0.363, -1.092, 0.517, 1.523, -0.63]

# Pose of the arm's base link (URDF frame, not PyBullet's centre of mass) in the world: the
# base stands on the table top.
base:
  position: [0.0, 0.0, 0.0]
  quaternion: [1.0, 0.0, 0.0, 0.0]
  fixed: true

hand:
  urdf: deformable_gym://assets/robots/urdf/shadow_hand.urdf
  root_link: rh_forearm
  # Rest posture (rad); joints not listed rest at 0. Wrist flexion WRJ1 -0.6 keeps the
  # forearm and iiwa links 5-6 off the table in palm-down grasps.
  rest:
    rh_WRJ1: -0.6

# Fixed joint from the flange face to the hand's forearm (URDF origin of the mount joint).
mount:
  parent: lbr_iiwa_link_7
  child: rh_forearm
  xyz: [0.0, 0.0, 0.045]
  rpy: [0.0, 0.0, 0.0]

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
  lbr_iiwa_link_3: [[0.0, 0.03, 0.13, 0.07]]
  lbr_iiwa_link_4: [[0.0, 0.0, 0.0, 0.07], [0.0, 0.067, 0.034, 0.07]]
  lbr_iiwa_link_5: [[0.0, 0.021, 0.076, 0.065], [0.0, 0.0, 0.18, 0.06]]
  lbr_iiwa_link_6: [[0.0, 0.0, 0.0, 0.065]]
  lbr_iiwa_link_7: [[0.0, 0.0, 0.02, 0.05]]
  rh_forearm: [[0.0, 0.0, 0.05, 0.06], [0.0, 0.0, 0.12, 0.06], [0.0, -0.01, 0.19, 0.04]]
  rh_wrist: [[0.0, 0.0, 0.015, 0.02]]
  rh_palm: [[-0.025, 0.0, 0.02, 0.012], [0.01, 0.0, 0.02, 0.012], [0.035, 0.0, 0.02, 0.012],
            [-0.025, 0.0, 0.05, 0.012], [0.01, 0.0, 0.05, 0.012], [0.035, 0.0, 0.05, 0.012],
            [-0.025, 0.0, 0.08, 0.012], [0.01, 0.0, 0.08, 0.012], [0.035, 0.0, 0.08, 0.012]]
  rh_lfmetacarpal: [[0.0, 0.0, 0.026, 0.012], [0.0, 0.0, 0.05, 0.012]]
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
