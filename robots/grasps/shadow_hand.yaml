# Finger synergies and scripted-operator approach rules of the Shadow Hand, per grasp type.
# Parsed by hgrasp_torch.sim.grasps.GraspRecipe (schema below); referenced by
# robots/iiwa_shadow.yaml (key `grasps`). Designed and measured at the one physics setting of
# hgrasp_torch.sim.config.PhysicsConfig (1/480 s, 100 solver iterations, cone friction,
# hand/table friction 1.0); experiments/exclusivity_matrix.py measures them.
#
# Schema of one entry:
#   wrist:    joint -> angle (rad) held through the whole rollout (the arm sets the palm pose)
#   efforts:  force limits (N m): keys are joint names or groups FF MF RF LF (fingers),
#             TH (thumb), WR (wrist); `default` for the rest
#   preshape: joint -> angle at the start; unnamed hand joints are 0
#   stages:   closing, in order; each ramps its targets linearly over `ramp` x `duration`
#             seconds and then holds them for the rest of `duration`
#   approach: the scripted operator's rule (hgrasp_torch.sim.grasps) from the object's geometry
#             to theta = [x_grasp, x_via, q_grasp] and its natural variation (`jitter`)
#
# Palm-frame conventions (rh_palm): +z from the wrist towards the fingers, -y out of the palm
# (the side the palm faces), +x towards the thumb. theta refers to the tool frame of the robot
# description (robots/iiwa_shadow.yaml, key `tool`); the rules below place the palm frame and
# convert.

precision:
  # Fingertip pinch from above: thumb against index and middle; ring and little straight.
  # Thumb and fingers start 0.75 cm from the surface on either side and close together
  # (ramped targets), so the object is not pushed over before both sides touch. Index and
  # middle close by their knuckles (J3) only, J2/J1 stay at the pre-shape: flexing J2/J1 as
  # well curled the tips upwards along the object and tipped it 18-22 deg in the pinch on
  # average (the tipped ones lost the index contact in the lift and fell in the shake);
  # knuckles only: 9-12 deg. The pinch sits 3 mm above the object's centre (P1's tips
  # otherwise slid up off the 4 cm cylinder in 3 of 20).
  wrist: {rh_WRJ2: 0.0, rh_WRJ1: -0.6}
  efforts: {default: 6.0, WR: 30.0}
  preshape:
    {rh_THJ5: 0.6, rh_THJ4: 1.22, rh_THJ3: 0.0, rh_THJ2: -0.4, rh_THJ1: 0.3,
     rh_FFJ3: 0.6, rh_FFJ2: 0.6, rh_FFJ1: 0.6, rh_MFJ3: 0.6, rh_MFJ2: 0.6, rh_MFJ1: 0.6}
  stages:
    - duration: 0.3
      ramp: 0.7
      targets:
        {rh_FFJ3: 1.0, rh_MFJ3: 1.0, rh_THJ3: -0.2, rh_THJ2: 0.4, rh_THJ1: 0.0}
  approach:
    rule: pinch_from_above
    finger_direction: [0.0, -1.0, 0.0]  # world direction of palm +z (reachable: +-y)
    pinch_point: [0.023, -0.08, 0.107]   # palm frame: where the object's axis goes
    above_center: 0.003                  # pinch 3 mm above the object's centre
    via_offset: [0.0, 0.0, 0.06]         # via point minus grasp point (world)
    jitter: {position: 0.003, yaw: 0.03}

power:
  # Palm on top of the object, then staged closing: thumb under, proximal joints (to their
  # limit under the force limit), then the distal joints wrap below the equator (shorter
  # stages, stronger motors and deeper proximal flexion than a plain staged wrap: 8/8 on
  # the 650 g, mu 0.8 spheres, where 1.3 rad at 6 N m held 6/8).
  wrist: {rh_WRJ2: 0.0, rh_WRJ1: -0.6}
  efforts: {default: 9.0, WR: 30.0}  # 4.5x the URDF's finger efforts: the 650 g spheres
  preshape: {}
  # Thumb and proximal stages 0.15 s each (0.25 s gives the same exclusivity matrix within
  # 1 of 20 per cell, W1/W2 20 of 20), the distal wrap keeps its 0.3 s.
  stages:
    - duration: 0.15
      ramp: 0.7
      targets: {rh_THJ5: 0.6, rh_THJ4: 1.22, rh_THJ3: 0.2, rh_THJ2: 0.6, rh_THJ1: 0.8}
    - duration: 0.15
      ramp: 0.7
      targets: {rh_FFJ3: 1.5, rh_MFJ3: 1.5, rh_RFJ3: 1.5, rh_LFJ3: 1.5, rh_LFJ5: 0.4}
    - duration: 0.3
      ramp: 0.7
      targets:
        {rh_FFJ2: 1.2, rh_FFJ1: 1.2, rh_MFJ2: 1.2, rh_MFJ1: 1.2, rh_RFJ2: 1.2, rh_RFJ1: 1.2,
         rh_LFJ2: 1.2, rh_LFJ1: 1.2}
  approach:
    rule: palm_on_top
    finger_direction: [0.0, -1.0, 0.0]
    object_in_palm: [0.01, 0.075]   # palm-frame (x, z) of the object's centre
    press: 0.004                    # palm this far below the object's top (m)
    via_offset: [0.0, 0.0, 0.08]
    jitter: {position: 0.003, yaw: 0.03}

medium_wrap:
  # Side approach, thumb up, fingers horizontal; the palm stays 9 cm above the table so no
  # part of the hand touches it (a lower palm leaned on the table and failed at 200
  # solver iterations), the object's axis lies 8 cm along the palm, 1.2 cm from the palm surface,
  # and every finger wraps to its limit under the force limit.
  wrist: {rh_WRJ2: 0.1745, rh_WRJ1: 0.0}
  efforts: {default: 6.0, WR: 30.0}
  preshape: {}
  stages:
    - duration: 0.4
      ramp: 0.7
      targets:
        {rh_FFJ3: 1.5, rh_FFJ2: 1.5, rh_FFJ1: 1.5, rh_MFJ3: 1.5, rh_MFJ2: 1.5, rh_MFJ1: 1.5,
         rh_RFJ3: 1.5, rh_RFJ2: 1.5, rh_RFJ1: 1.5, rh_LFJ3: 1.5, rh_LFJ2: 1.5, rh_LFJ1: 1.5,
         rh_THJ5: 0.4, rh_THJ4: 1.1, rh_THJ2: 0.3, rh_THJ1: 0.6}
  approach:
    rule: side_wrap
    finger_direction: [0.0, -1.0, 0.0]
    palm_height: 0.09       # palm-frame origin above the table (m)
    gap: 0.012              # object surface to the palm plane (m)
    along: 0.08             # object axis along palm +z (m)
    via_offset_palm: [0.0, 0.05, -0.03]  # via minus grasp, palm frame: back off and out
    jitter: {position: 0.002, yaw: 0.03}  # the 1.2 cm gap tolerates less
