# PAL TIAGo Pro: a cross-embodiment target (omnidirectional base, 7-DoF arms with PAL Pro parallel grippers,
# a head camera only: the wrist cameras are mounted here on the grippers, as a user would bolt them on).
id: tiago_pro
description: PAL TIAGo Pro with two 7-DoF arms, PAL Pro grippers, torso lift, omni base, pan-tilt head camera
urdf: tiago_pro_description/robots/tiago_pro.urdf
# the mecanum wheels (URDF continuous) spin under the planar base; the grippers are drawn from their closure
locked_joints: ["wheel_*", "gripper_*"]
base:
  type: planar
  drive: holonomic  # omni_base: mecanum wheels
  frame: base_footprint
  # the base's collision boxes (0.717 x 0.497 m), plus margin
  footprint: [[0.37, 0.26], [-0.37, 0.26], [-0.37, -0.26], [0.37, -0.26]]
  max_linear_velocity: 0.5
  max_angular_velocity: 1.0
  max_linear_acceleration: 0.5
  max_angular_acceleration: 1.0
torso: [torso_lift_joint]
head: [head_1_joint, head_2_joint]
# grasp frames in the TIAGo convention (docs/robots.md, "Grasp frames": x the approach out of the palm, z the
# axis the gripper closes along, the grasp centre at the origin): the gripper base link has its fingers along
# +z, closing along y; the grasp frame's x is base z, its z base y, its y = z cross x base x, at the centre of
# the fingertip pads (13.5 cm out)
frames:
  right_grasp_frame:
    parent: gripper_right_base_link
    offset: {xyz: [0.0, 0.0, 0.135], rpy: [-1.570796, -1.570796, 0.0]}
  left_grasp_frame:
    parent: gripper_left_base_link
    offset: {xyz: [0.0, 0.0, 0.135], rpy: [-1.570796, -1.570796, 0.0]}
arms:
  right:
    joints: [arm_right_1_joint, arm_right_2_joint, arm_right_3_joint, arm_right_4_joint, arm_right_5_joint,
             arm_right_6_joint, arm_right_7_joint]
    ee_frame: right_grasp_frame
    wrist_link: arm_right_7_link
    elbow_link: arm_right_4_link
    gripper:
      # gripper_right_finger_joint and its five URDF mimics (multiplier +1 or -1); closed: the fingertip
      # pads 66 mm apart, the cola can's width (open: 80 mm)
      joints: [gripper_right_finger_joint, gripper_right_inner_finger_left_joint,
               gripper_right_fingertip_left_joint, gripper_right_inner_finger_right_joint,
               gripper_right_fingertip_right_joint, gripper_right_outer_finger_right_joint]
      open: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      closed: [0.18, 0.18, -0.18, 0.18, -0.18, 0.18]
    # the hand where TIAGo++ carries it (the same pose in the base frame), and a tuck that turns in a
    # 0.63 m disc instead of 0.72 m: scripts/robot_postures.py --robot tiago_pro --samples 6000
    carried_posture: [-0.224, 1.134, 1.212, -1.998, 1.188, 2.671, -1.224]
    navigation_posture: [-1.197, -1.673, -2.325, -1.301, 3.317, 2.604, 1.852]
    approach_axis: [1.0, 0.0, 0.0]
  left:
    joints: [arm_left_1_joint, arm_left_2_joint, arm_left_3_joint, arm_left_4_joint, arm_left_5_joint,
             arm_left_6_joint, arm_left_7_joint]
    ee_frame: left_grasp_frame
    wrist_link: arm_left_7_link
    elbow_link: arm_left_4_link
    gripper:
      joints: [gripper_left_finger_joint, gripper_left_inner_finger_left_joint,
               gripper_left_fingertip_left_joint, gripper_left_inner_finger_right_joint,
               gripper_left_fingertip_right_joint, gripper_left_outer_finger_right_joint]
      open: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      closed: [0.18, 0.18, -0.18, 0.18, -0.18, 0.18]
    carried_posture: [2.000, -1.542, -2.548, -1.395, 0.811, -1.585, 1.091]
    navigation_posture: [2.081, -2.314, 2.434, -1.667, 1.451, 2.277, 1.614]
    approach_axis: [1.0, 0.0, 0.0]
head_camera: head
cameras:
  head:
    frame: head_front_camera_link  # x forward: the optical frame is the usual (-pi/2, 0, -pi/2) from it
    offset: {xyz: [0.0, 0.0, 0.0], rpy: [-1.570796, 0.0, -1.570796]}
    width: 640
    height: 480
    hfov_deg: 70.0
  # Wrist cameras bolted on the gripper base: 7 cm off its axis on the side across the closing plane
  # (base +x: above the hand in the rolled side grasp, where TIAGo++'s wrist cameras sit), 3 cm out,
  # looking along the fingers (base z) tilted 20 deg toward them; the image's down toward the gripper.
  right_wrist:
    frame: gripper_right_base_link
    offset: {xyz: [0.07, 0.0, 0.03], rpy: [-0.349066, 0.0, 1.570796]}
    width: 400
    height: 240
    hfov_deg: 80.0
    depth_min_m: 0.07
  left_wrist:
    frame: gripper_left_base_link
    offset: {xyz: [0.07, 0.0, 0.03], rpy: [-0.349066, 0.0, 1.570796]}
    width: 400
    height: 240
    hfov_deg: 80.0
    depth_min_m: 0.07
neutral:
  torso_lift_joint: 0.15
  head_2_joint: -0.35
joint_velocity_scale: 1.0
joint_acceleration_limit: 2.0
