# The ARMM room's optical tracker: eight OptiTrack Flex 13 on a truss around the two arms, as in
# the paper's Figure 2 (docs/algorithms.md: optical tracking). Positions and aim points in {G} (m; z up, the arms' bases at
# x = ±0.65 m on the floor, the patient table between them). Cameras 1 and 5 sit low at the
# patient, 3 and 7 face the manipulators, 2, 4, 6 and 8 look down over everything from the truss
# corners. Read by drivers/natnet/rig.py, for the simulated tracker (`simulation.tracker.rig_file`
# names another file) and for the console's drawing of the cameras (`tracking.camera_rig_file`).
defaults:
  fov_h_deg: 56.0
  fov_v_deg: 46.0
  width: 1280
  height: 1024
  max_range_m: 6.0
cameras:
  - {name: "1", position_m: [0.0, -1.7, 0.7], target_m: [0.0, 0.0, 0.3]}     # low, at the patient
  - {name: "2", position_m: [-2.1, -1.6, 2.4], target_m: [0.0, 0.0, 0.3]}    # truss corner, over all
  - {name: "3", position_m: [-2.2, 0.0, 1.9], target_m: [-0.5, 0.0, 0.45]}   # at the UR10
  - {name: "4", position_m: [2.1, -1.6, 2.4], target_m: [0.0, 0.0, 0.3]}     # truss corner, over all
  - {name: "5", position_m: [0.0, 1.7, 0.7], target_m: [0.0, 0.0, 0.3]}      # low, at the patient
  - {name: "6", position_m: [2.1, 1.6, 2.4], target_m: [0.0, 0.0, 0.3]}      # truss corner, over all
  - {name: "7", position_m: [2.2, 0.0, 1.9], target_m: [0.5, 0.0, 0.45]}     # at the UR5
  - {name: "8", position_m: [-2.1, 1.6, 2.4], target_m: [0.0, 0.0, 0.3]}     # truss corner, over all
