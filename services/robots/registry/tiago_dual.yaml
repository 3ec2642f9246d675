# PAL TIAGo++ (dual arm): the source embodiment (stand-in for the paper's Agibot G1).
id: tiago_dual
description: PAL TIAGo++ with two 7-DoF arms, Hey5 hands, torso lift, pan-tilt head with an RGB-D camera
urdf: tiago_description/robots/tiago_dual.urdf
locked_joints: ["caster_*", "suspension_*", "wheel_*", "hand_*"]
base:
  type: planar
  frame: base_footprint
  # 16-gon of radius 0.28 m (the PMB-2 base is a 0.27 m disc, plus margin)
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
    joints: [arm_right_1_joint, arm_right_2_joint, arm_right_3_joint, arm_right_4_joint, arm_right_5_joint,
             arm_right_6_joint, arm_right_7_joint]
    ee_frame: hand_right_grasping_frame
    wrist_link: wrist_right_ft_tool_link
    elbow_link: arm_right_4_link
    gripper:
      joints: [hand_right_index_virtual_1_joint, hand_right_index_flex_1_joint, hand_right_index_virtual_2_joint, hand_right_index_flex_2_joint, hand_right_index_virtual_3_joint, hand_right_index_flex_3_joint, hand_right_middle_virtual_1_joint, hand_right_middle_flex_1_joint, hand_right_middle_virtual_2_joint, hand_right_middle_flex_2_joint, hand_right_middle_virtual_3_joint, hand_right_middle_flex_3_joint, hand_right_ring_virtual_1_joint, hand_right_ring_flex_1_joint, hand_right_ring_virtual_2_joint, hand_right_ring_flex_2_joint, hand_right_ring_virtual_3_joint, hand_right_ring_flex_3_joint, hand_right_little_virtual_1_joint, hand_right_little_flex_1_joint, hand_right_little_virtual_2_joint, hand_right_little_flex_2_joint, hand_right_little_virtual_3_joint, hand_right_little_flex_3_joint, hand_right_thumb_virtual_1_joint, hand_right_thumb_flex_1_joint, hand_right_thumb_virtual_2_joint, hand_right_thumb_flex_2_joint]
      open: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      closed: [0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70]
    carried_posture: [-0.003, -0.531, 0.969, 1.634, -1.209, 0.582, 0.405]
    # hands beside the body (0.12 m ahead, 0.26 m out, 0.87 m up): with the left's, the robot turns in a
    # 0.51 m disc instead of the carried posture's 0.75 m. A search over postures 5 cm inside the limits,
    # self-collision free at every head pan/tilt, grippers not in front of the torso (where the other arm
    # reaches) and 0.6-1.0 m up (below the head, above the base)
    navigation_posture: [-0.783, 1.521, 2.237, 2.165, -1.792, 1.07, 0.529]
    approach_axis: [1.0, 0.0, 0.0]  # hand_grasping_frame: +x out of the palm (the wrist is 13 cm along -x)
  left:
    joints: [arm_left_1_joint, arm_left_2_joint, arm_left_3_joint, arm_left_4_joint, arm_left_5_joint,
             arm_left_6_joint, arm_left_7_joint]
    ee_frame: hand_left_grasping_frame
    wrist_link: wrist_left_ft_tool_link
    elbow_link: arm_left_4_link
    gripper:
      joints: [hand_left_index_virtual_1_joint, hand_left_index_flex_1_joint, hand_left_index_virtual_2_joint, hand_left_index_flex_2_joint, hand_left_index_virtual_3_joint, hand_left_index_flex_3_joint, hand_left_middle_virtual_1_joint, hand_left_middle_flex_1_joint, hand_left_middle_virtual_2_joint, hand_left_middle_flex_2_joint, hand_left_middle_virtual_3_joint, hand_left_middle_flex_3_joint, hand_left_ring_virtual_1_joint, hand_left_ring_flex_1_joint, hand_left_ring_virtual_2_joint, hand_left_ring_flex_2_joint, hand_left_ring_virtual_3_joint, hand_left_ring_flex_3_joint, hand_left_little_virtual_1_joint, hand_left_little_flex_1_joint, hand_left_little_virtual_2_joint, hand_left_little_flex_2_joint, hand_left_little_virtual_3_joint, hand_left_little_flex_3_joint, hand_left_thumb_virtual_1_joint, hand_left_thumb_flex_1_joint, hand_left_thumb_virtual_2_joint, hand_left_thumb_flex_2_joint]
      open: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      closed: [0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70, 0.70]
    carried_posture: [-0.277, -0.469, 0.667, 1.747, 1.478, -0.627, 1.096]
    navigation_posture: [-1.128, 1.521, 2.605, 2.152, -1.433, 1.011, -1.001]
    approach_axis: [1.0, 0.0, 0.0]  # hand_grasping_frame: +x out of the palm (the wrist is 13 cm along -x)
head_camera: head
cameras:
  head:
    frame: xtion_rgb_optical_frame
    width: 640
    height: 400
    hfov_deg: 58.0
  # Wrist cameras: fixed offsets from the wrist force-torque tool link, 10 cm off the hand on the
  # side opposite the thumb (link +y; above the hand in the rolled side grasp), 4 cm back, optical
  # axis along the approach direction (link x) tilted 20 deg toward the fingers. The arms are
  # mirrored, and so is this mount: both use the same offset.
  right_wrist:
    frame: wrist_right_ft_tool_link
    offset: {xyz: [-0.04, 0.10, 0.0], rpy: [2.792527, -1.570796, 0.0]}
    width: 400
    height: 240
    hfov_deg: 80.0
    depth_min_m: 0.07
  left_wrist:
    frame: wrist_left_ft_tool_link
    offset: {xyz: [-0.04, 0.10, 0.0], rpy: [2.792527, -1.570796, 0.0]}
    width: 400
    height: 240
    hfov_deg: 80.0
    depth_min_m: 0.07
neutral:
  torso_lift_joint: 0.15
  head_2_joint: -0.35
joint_velocity_scale: 1.0
pybullet_drop_links: ["caster_*", "hand_*_safety_box"]  # the safety boxes have no visual: pybullet would draw their collision box
joint_acceleration_limit: 2.0
