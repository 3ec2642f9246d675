# Willow Garage PR2: a cross-embodiment target with a different morphology from the TIAGo++ source
# (holonomic base, 7-DoF arms with continuous forearm and wrist rolls, parallel grippers, stereo head,
# forearm cameras).
id: pr2
description: Willow Garage PR2 with two 7-DoF arms, parallel grippers, torso lift, pan-tilt stereo head, forearm cameras
urdf: pr2_description/urdf/pr2.urdf
# the grippers are drawn from their closure (arms.*.gripper); the tilting laser holds still
locked_joints: ["*_gripper_*", "laser_tilt_mount_joint"]
base:
  type: planar
  drive: holonomic  # four powered casters: it translates sideways and turns at once
  frame: base_footprint
  # the 0.668 m square base, plus margin
  footprint: [[0.34, 0.34], [-0.34, 0.34], [-0.34, -0.34], [0.34, -0.34]]
  max_linear_velocity: 0.5
  max_angular_velocity: 1.0
  max_linear_acceleration: 0.5
  max_angular_acceleration: 1.0
torso: [torso_lift_joint]
head: [head_pan_joint, head_tilt_joint]
# grasp frames in the TIAGo convention (docs/robots.md, "Grasp frames": x the approach out of the palm, z the
# axis the gripper closes along, the grasp centre at the origin): r_gripper_tool_frame lies between the
# fingertips with x out of the palm and the fingers closing along its y, so the grasp frame is it turned
# -90 deg about x (grasp z = tool y, grasp y = -tool z)
frames:
  r_grasp_frame:
    parent: r_gripper_tool_frame
    offset: {xyz: [0.0, 0.0, 0.0], rpy: [-1.570796, 0.0, 0.0]}
  l_grasp_frame:
    parent: l_gripper_tool_frame
    offset: {xyz: [0.0, 0.0, 0.0], rpy: [-1.570796, 0.0, 0.0]}
arms:
  right:
    joints: [r_shoulder_pan_joint, r_shoulder_lift_joint, r_upper_arm_roll_joint, r_elbow_flex_joint,
             r_forearm_roll_joint, r_wrist_flex_joint, r_wrist_roll_joint]
    ee_frame: r_grasp_frame
    wrist_link: r_wrist_roll_link
    elbow_link: r_elbow_flex_link
    gripper:
      # one closure drives all six finger joints (their URDF mimics, multiplier 1); closed: the fingertip
      # pads 66 mm apart, the width of the cola can (0 would close them to touching, through the can)
      joints: [r_gripper_l_finger_joint, r_gripper_r_finger_joint, r_gripper_l_finger_tip_joint,
               r_gripper_r_finger_tip_joint, r_gripper_l_parallel_root_joint, r_gripper_r_parallel_root_joint]
      open: [0.548, 0.548, 0.548, 0.548, 0.548, 0.548]
      closed: [0.37, 0.37, 0.37, 0.37, 0.37, 0.37]
    # the hand where TIAGo++ carries it (the same pose in the base frame), and a tuck that turns in a
    # 0.69 m disc instead of 0.82 m: scripts/robot_postures.py --robot pr2 --samples 6000
    carried_posture: [-0.326, -0.024, 0.699, -2.096, -1.602, -2.094, -1.251]
    navigation_posture: [-0.592, 0.735, -3.768, -1.800, -0.917, -1.795, 2.796]
    approach_axis: [1.0, 0.0, 0.0]
  left:
    joints: [l_shoulder_pan_joint, l_shoulder_lift_joint, l_upper_arm_roll_joint, l_elbow_flex_joint,
             l_forearm_roll_joint, l_wrist_flex_joint, l_wrist_roll_joint]
    ee_frame: l_grasp_frame
    wrist_link: l_wrist_roll_link
    elbow_link: l_elbow_flex_link
    gripper:
      joints: [l_gripper_l_finger_joint, l_gripper_r_finger_joint, l_gripper_l_finger_tip_joint,
               l_gripper_r_finger_tip_joint, l_gripper_l_parallel_root_joint, l_gripper_r_parallel_root_joint]
      open: [0.548, 0.548, 0.548, 0.548, 0.548, 0.548]
      closed: [0.37, 0.37, 0.37, 0.37, 0.37, 0.37]
    carried_posture: [1.824, -0.412, 0.909, -2.089, -0.205, -0.316, -0.620]
    navigation_posture: [1.492, 1.258, 1.593, -1.387, 0.405, -1.752, -1.014]
    approach_axis: [1.0, 0.0, 0.0]
head_camera: head
cameras:
  # the wide stereo pair's left optical frame (640 x 480, 90 deg)
  head:
    frame: wide_stereo_optical_frame
    width: 640
    height: 480
    hfov_deg: 90.0
  # the forearm cameras (the PR2's own "wrist" views), looking along the forearm at the gripper
  right_wrist:
    frame: r_forearm_cam_optical_frame
    width: 640
    height: 480
    hfov_deg: 90.0
    depth_min_m: 0.07
  left_wrist:
    frame: l_forearm_cam_optical_frame
    width: 640
    height: 480
    hfov_deg: 90.0
    depth_min_m: 0.07
neutral:
  torso_lift_joint: 0.15
  head_tilt_joint: 0.5
  r_gripper_l_finger_joint: 0.548
  r_gripper_r_finger_joint: 0.548
  r_gripper_l_finger_tip_joint: 0.548
  r_gripper_r_finger_tip_joint: 0.548
  r_gripper_l_parallel_root_joint: 0.548
  r_gripper_r_parallel_root_joint: 0.548
  l_gripper_l_finger_joint: 0.548
  l_gripper_r_finger_joint: 0.548
  l_gripper_l_finger_tip_joint: 0.548
  l_gripper_r_finger_tip_joint: 0.548
  l_gripper_l_parallel_root_joint: 0.548
  l_gripper_r_parallel_root_joint: 0.548
joint_velocity_scale: 1.0
joint_acceleration_limit: 2.0
# concave links whose one convex hull (what pybullet collides) fills space the hands work in: the base's
# mesh holds its rear column (to 0.66 m), so its hull spans the space over the base plate (16 cm of it over
# the front); the torso lift's and the shoulder pans' hulls close over the upper arms' and hands' way
pybullet_convex_decomposition: [base_link, torso_lift_link, "*_shoulder_pan_link"]
# Pairs that never touch but come within the planner's self margin, or whose convex hulls (what the
# checker collides) overlap where the meshes do not: the head's tilt link and the torso lift (a 61 x 41
# grid of the head's pan and tilt: never touching); the base's column and the shoulder pans over it (the
# torso at its lowest, 2000 postures: never closer than 1.6 cm); the upper arm's elbow clevis around the
# forearm, and the forearm's wrist clevis around the fingers (3000 random arm postures within the limits:
# the meshes never closer than 6.8 mm; their hulls overlap at most elbow and wrist bends)
self_collision_skip_pairs: [[torso_lift_link, head_tilt_link],
                            [base_link, r_shoulder_pan_link], [base_link, l_shoulder_pan_link],
                            [r_upper_arm_link, r_forearm_link], [l_upper_arm_link, l_forearm_link],
                            [r_forearm_link, r_gripper_l_finger_link], [r_forearm_link, r_gripper_r_finger_link],
                            [l_forearm_link, l_gripper_l_finger_link], [l_forearm_link, l_gripper_r_finger_link]]
# the PR2's link hulls are fatter than TIAGo's (its clevises, the base's column): the checker found hull
# overlaps of up to 1.2 cm where the planner's meshes kept the default 1 cm apart
self_collision_margin_m: 0.025
