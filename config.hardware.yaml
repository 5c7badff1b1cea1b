# ARMM daemon configuration for the lab: the same daemon as config.yaml, pointed at real hardware.
#   armm-server --config config.hardware.yaml
# Only the drivers differ from config.yaml; every planner, hand and workspace setting is the same.
# Before the first run: put both robots in remote control, set their IPs below, and check that the
# daemon machine reaches ports 29999 (dashboard), 30002 (secondary interface) and 30004 (RTDE).
# Check the tracker's network (Motive streaming unicast to this machine), the CAN interface
# (`ip link set can0 up type can bitrate 1000000`) and the servo's serial port (dialout group).

arms:
  ur10:                       # carries the electromagnet (coil)
    model: ur10
    base: {position_mm: [-650.0, 0.0, 0.0], rotvec_rad: [0.0, 0.0, 0.0]}
    control_rate_hz: 125      # CB3 controller (UR10 without "e"); an e-Series streams at 500
    joint_velocity_limits_rad_s: [1.05, 1.05, 1.05, 1.57, 1.57, 1.57]
    joint_acceleration_limits_rad_s2: [3.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    stop_acceleration_rad_s2: 4.0
    initial_q_rad: [3.1416, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
    tool: {kind: coil, offset_mm: [0.0, 0.0, 180.0], body: UR10}
    driver:
      kind: ur
      host: 192.168.1.10      # the UR10's controller
      watchdog_hz: 10.0       # the program stops the arm if commands come less often
      power_up: false         # the operator powers up and releases the brakes at the pendant
      reconnect_max_s: 5.0
  ur5:                        # carries the ultrasound transducer
    model: ur5
    base: {position_mm: [650.0, 0.0, 0.0], rotvec_rad: [0.0, 0.0, 0.0]}
    control_rate_hz: 125
    joint_velocity_limits_rad_s: [1.05, 1.05, 1.05, 1.57, 1.57, 1.57]
    joint_acceleration_limits_rad_s2: [3.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    stop_acceleration_rad_s2: 4.0
    initial_q_rad: [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
    tool: {kind: us_probe, offset_mm: [0.0, 0.0, 120.0], body: UR5}
    driver: {kind: ur, host: 192.168.1.11, watchdog_hz: 10.0, power_up: false}

planner:
  qp_solver: daqp

workspace:
  center_mm: [0.0, 0.0, 0.0]
  radius_mm: 1300.0
  floor_z_mm: 0.0

tracking:
  driver: {kind: natnet, server: 192.168.1.20, local_ip: 192.168.1.5, natnet_version: "4.1", rate_hz: 120.0}
  lost_after_s: 0.05
  registration: {store: /var/lib/armm/registration.json}   # POST /api/v1/registration/workspace {"auto": true}

coil:
  driver: {kind: cia402, transport: canopen, interface: socketcan, channel: can0, node_id: 1, mode: cst,
           slew_a_s: 10.0}         # over EtherCAT: {kind: cia402, transport: ethercat, ifname: eth1}
  current_limit_a: 6.0
  hard_limit_a: 15.0

cid:
  driver: {kind: dynamixel, port: /dev/ttyUSB0, baudrate: 57600, servo_id: 1, gear_radius_mm: 10.0}
  max_speed_mm_s: 10.0

hand:
  label: HAND
  resume: explicit            # in the OR, a clinician resumes the arm after the hand has left

control:
  arm_process: separate       # each arm's loop in a control process of its own
  realtime: {enabled: true, priority: 80, lock_memory: true,   # SCHED_FIFO where granted (docs/architecture.md)
             daemon_priority: 20}                          # the daemon's loop too, below the arm loops

simulation:
  ur_arms: []                 # real robots: the daemon simulates none of them

catheter:                     # calibrate EI and the field map's gain against the catheter in use
  field_map: {file: data/coil_field_map_1A.csv}   # replace with the lab's teslameter survey
  bending_stiffness_nm2: 6.0e-4
  free_length_mm: 50.0

access:
  state_dir: /var/lib/armm    # tokens.json, the first-start token, audit.db (keep it on a backed-up disk)
  allowed_hosts: [armm.lab.local, 192.168.1.5, localhost, 127.0.0.1]   # the names the consoles use for this host

operator:
  presence_timeout_s: 10.0    # the console renews every 3 s; a closed tab or a cut cable: standby, coil to 0 A
