# PAL TIAGo (single arm): the cross-embodiment target (stand-in for the paper's Linearbot).
id: tiago
description: PAL TIAGo with one 7-DoF arm, Hey5 hand, torso lift, pan-tilt head with an RGB-D camera
urdf: tiago_description/robots/tiago.urdf
locked_joints: ["caster_*", "suspension_*", "wheel_*", "hand_*"]
base:
  type: planar
  frame: base_footprint
  footprint: [[0.28, 0.0], [0.2587, 0.1072], [0.198, 0.198], [0.1072, 0.2587], [0.0, 0.28], [-0.1072, 0.2587],
              [-0.198, 0.198], [-0.2587, 0.1072], [-0.28, 0.0], [-0.2587, -0.1072], [-0.198, -0.198],
              [-0.1072, -0.2587], [0.0, -0.28], [0.1072, -0.2587], [0.198, -0.198], [0.2587, -0.1072]]
  max_linear_velocity: 0.5
  max_angular_velocity: 1.0
  max_linear_acceleration: 0.5
  max_angular_acceleration: 1.0
torso: [torso_lift_joint]
head: [head_1_joint, head_2_joint]
arms:
  right:
    joints: [arm_1_joint, arm_2_joint, arm_3_joint, arm_4_joint, arm_5_joint, arm_6_joint, arm_7_joint]
    ee_frame: hand_grasping_frame
    wrist_link: wrist_ft_tool_link
    elbow_link: arm_4_link
    gripper:
      joints: [hand_index_virtual_1_joint, hand_index_flex_1_joint, hand_index_virtual_2_joint, hand_index_flex_2_joint, hand_index_virtual_3_joint, hand_index_flex_3_joint, hand_middle_virtual_1_joint, hand_middle_flex_1_joint, hand_middle_virtual_2_joint, hand_middle_flex_2_joint, hand_middle_virtual_3_joint, hand_middle_flex_3_joint, hand_ring_virtual_1_joint, hand_ring_flex_1_joint, hand_ring_virtual_2_joint, hand_ring_flex_2_joint, hand_ring_virtual_3_joint, hand_ring_flex_3_joint, hand_little_virtual_1_joint, hand_little_flex_1_joint, hand_little_virtual_2_joint, hand_little_flex_2_joint, hand_little_virtual_3_joint, hand_little_flex_3_joint, hand_thumb_virtual_1_joint, hand_thumb_flex_1_joint, hand_thumb_virtual_2_joint, hand_thumb_flex_2_joint]
      open: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      closed: [0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70]
    carried_posture: [0.48, -0.939, -2.99, 1.925, 0.13, -0.828, -1.016]
    # the hand at the robot's right side (0.08 m ahead, 0.25 m out, 0.77 m up): turns in a 0.45 m disc
    # instead of 0.84 m (search as in tiago_dual.yaml)
    navigation_posture: [2.536, -1.521, 0.516, 1.834, -1.329, 0.902, -0.174]
    approach_axis: [1.0, 0.0, 0.0]  # hand_grasping_frame: +x out of the palm (the wrist is 13 cm along -x)
head_camera: head
cameras:
  head:
    frame: xtion_rgb_optical_frame
    width: 640
    height: 400
    hfov_deg: 58.0
  right_wrist:
    frame: wrist_ft_tool_link
    offset: {xyz: [-0.04, 0.10, 0.0], rpy: [2.792527, -1.570796, 0.0]}
    width: 400
    height: 240
    hfov_deg: 80.0
    depth_min_m: 0.07
pybullet_drop_links: ["hand_safety_box"]  # no visual: pybullet would draw its collision box
neutral:
  torso_lift_joint: 0.15
  head_2_joint: -0.35
