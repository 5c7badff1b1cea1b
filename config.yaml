# ARMM daemon configuration: the embedded simulated hardware, as `armm-server` runs by default.
# Every device is reached through its real driver (UR RTDE, NatNet, CiA 402 over CANopen,
# Dynamixel 2.0) on loopback, python-can's udp_multicast bus and a pty;
# `simulation` below makes the daemon serve the simulated devices at those addresses. For real
# hardware, see config.hardware.yaml: point the drivers at it and drop `simulation`.
# Schema: config.schema.json (regenerate with `armm-server --print-config-schema`).
# Units are in the key names where they are not SI. Frames: {G} global workspace, z up.

arms:
  ur10:                       # carries the electromagnet (coil)
    model: ur10
    base: {position_mm: [-650.0, 0.0, 0.0], rotvec_rad: [0.0, 0.0, 0.0]}
    control_rate_hz: 500
    joint_velocity_limits_rad_s: [1.05, 1.05, 1.05, 1.57, 1.57, 1.57]
    joint_acceleration_limits_rad_s2: [3.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    stop_acceleration_rad_s2: 4.0
    initial_q_rad: [3.1416, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
    tool: {kind: coil, offset_mm: [0.0, 0.0, 180.0], body: UR10}
    driver: {kind: ur, host: 127.0.0.2}   # RTDE + secondary interface + dashboard
  ur5:                        # carries the ultrasound transducer
    model: ur5
    base: {position_mm: [650.0, 0.0, 0.0], rotvec_rad: [0.0, 0.0, 0.0]}
    control_rate_hz: 500
    joint_velocity_limits_rad_s: [1.05, 1.05, 1.05, 1.57, 1.57, 1.57]
    joint_acceleration_limits_rad_s2: [3.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    stop_acceleration_rad_s2: 4.0
    initial_q_rad: [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
    tool: {kind: us_probe, offset_mm: [0.0, 0.0, 120.0], body: UR5}
    driver: {kind: ur, host: 127.0.0.3}   # RTDE + secondary interface + dashboard

planner:
  attraction_speed_mm_s: 250.0   # K_a (eq. 5b)
  goal_radius_mm: 50.0           # r_g (eq. 5b)
  orientation_gain_1_s: 2.0
  max_tcp_speed_mm_s: 250.0
  max_angular_speed_rad_s: 1.0
  reached_tolerance_mm: 1.0
  reached_tolerance_deg: 0.5
  stall_time_s: 3.0
  qp_solver: daqp               # collision QP: daqp (exact active set) or osqp (ADMM, the paper's)

workspace:
  center_mm: [0.0, 0.0, 0.0]
  radius_mm: 1300.0
  floor_z_mm: 0.0

tracking:
  driver: {kind: natnet, server: 127.0.0.4, rate_hz: 120.0}   # NatNet 4.1, unicast
  lost_after_s: 0.05
  registration: {store: ~/.local/state/armm/registration.json}   # T_O^G once registered; max_rms_mm 1.0

coil:
  # udp_multicast: a CAN bus that reaches the simulation process (python-can's virtual bus stays in one process)
  driver: {kind: cia402, transport: canopen, interface: udp_multicast, channel: 239.74.163.1, node_id: 1, slew_a_s: 10.0}
  current_limit_a: 6.0
  hard_limit_a: 15.0

cid:
  driver: {kind: dynamixel, port: /tmp/armm-cid, baudrate: 57600, servo_id: 1, gear_radius_mm: 10.0}
  max_speed_mm_s: 10.0

ultrasound:
  enabled: true               # the UR5's probe: B-mode frames and the catheter tip found in them
  arm: ur5
  driver: {kind: openigtlink, host: 127.0.0.8, port: 18944, device: Image}   # PLUS's IMAGE stream

telemetry:
  rate_hz: 30.0

control:
  arm_process: separate       # each arm's loop in a control process of its own
  # Each arm's loop at SCHED_FIFO (where the OS allows it: CAP_SYS_NICE; refused, it runs at
  # niceness -10 and says so), as on the lab's host: a loop takes 0.12–0.14 of a core at 500 Hz, so
  # it starves nothing, and the simulated controllers below tick above it, as real ones do. Its
  # memory is not locked here: two locked arm processes ending together held both cores for
  # tens of milliseconds (the tracker fell silent at every other shutdown of a test daemon).
  realtime: {enabled: true, lock_memory: false, daemon_priority: 20}   # the daemon's loop at SCHED_FIFO 20, below the arm loops

simulation:
  process: separate           # the simulators in a child process of the daemon (in_daemon: on its event loop)
  ur_arms: [ur10, ur5]        # serve simulated UR controllers at these arms' driver hosts
  ur_process: true            # each simulated controller in a process of its own, at its full 500 Hz, as a
  ur_realtime_priority: 85    # real one is a box of its own; at SCHED_FIFO 85, above the arm loops (refused: normal)
  tracker: {model: cameras}   # a NatNet tracker at tracking.driver.server: the 8-camera rig, reconstructed as Motive would
  amplifier: {resistance_ohm: 3.4, inductance_h: 0.15}   # a CiA 402 coil drive on coil.driver's CAN bus
  cid: true                   # an MX-64(2.0) on a pty, linked at cid.driver.port
  ultrasound: {rate_hz: 10}   # a scanner at ultrasound.driver: the gel phantom (sim body PHANTOM) seen from the UR5
