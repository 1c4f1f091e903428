# The packing cell's parameters, every node in one file (packing_cell, launch/packing_cell.launch.py,
# or ros2 run fivebar_packing <node> --ros-args --params-file config/packing_cell.yaml).
# The /** prefix matches the nodes in any namespace (/fivebar by default, /cell2 and so on).
# Units: m only where stated, mm in the paper's frame, rad, rad/s, rad/s^2, rad/s^3, s, Hz.
# Write doubles with a decimal point (ROS parameter types are strict).
/**/synthesis_node:
  ros__parameters:
    points_file: ""          # "" = config/desired_path.yaml (Table 2); or a .yaml/.csv path
    population: 100          # NSGA-II population (4..5000)
    generations: 100         # per stage (1..100000)
    seed: 1                  # runs repeat exactly
    cycle_s: auto            # whole double cycle P->M->P->N->P in s (12.0 = the paper's 6 s per pick and place), or "auto": the shortest in the limits
    dwell_p_s: 0.3           # cranks stopped at P for the grasp
    dwell_m_s: 0.2           # ... at M and N for the release
    dwell_n_s: 0.2
    # Caps on both cranks besides config/servo.yaml's torque curve (cycle_s: auto plans within both).
    # Where they sit: at 10 rad/s (955 rpm at the motor, a third of its rated speed) the planned peak
    # torque reaches the curve less its margin, and the RMS torque stays under 90 % of the
    # continuous rating (bench/throughput_bench.py); faster caps buy little more (12 rad/s, 200 rad/s^2:
    # 9 % shorter) at 98 % of the continuous rating. The node defaults (6.0, 40.0, 5000.0) are the
    # conservative caps for a drive without its servo file.
    max_velocity: 10.0
    max_acceleration: 150.0
    max_jerk: 15000.0
    # state_dir (the last good result, state.json): packing_cell gives each cell its own,
    # /tmp/fivebar_packing/<namespace>-domain<ROS_DOMAIN_ID>/state; set it here to choose another
/**/trajectory_node:
  ros__parameters:
    motor_rate_hz: 500       # setpoint rate (50..1000), read-only after start
    lookahead_s: 0.1         # look-ahead in each message (node default 0.02): rides out a 100 ms stall of the
                             # stream path, seen on a loaded 2-core machine with 20 and 40 ms look-aheads
    lookahead_stride: 5      # a look-ahead point every 5 periods (10 ms at 500 Hz): 11 points, not 51; the
                             # bridge interpolates between them
    max_velocity: 10.0       # refuse profiles beyond these; start/stop moves keep within them (= synthesis_node's)
    max_acceleration: 150.0
    max_jerk: 15000.0
    move_max_acceleration: 40.0  # start, stop and resume moves: planned without the load model, so at caps
    move_max_jerk: 5000.0        # where the servo has torque to spare anywhere on the path
    crate_rows: 2            # Table 1: 365 mm / 180 mm
    crate_layers: 5          # Table 1: 330 mm / 60 mm
    auto_start: true         # start cycling when a profile arrives (simulation); false on a real cell
    markers_rate_hz: 20      # /fivebar/markers (RViz: config/fivebar.rviz), Hz; 0 = none
    markers_frame: fivebar   # the markers' frame_id: the paper's XOY frame in m (mm / 1000)
/**/can_bridge_node:
  ros__parameters:
    interface: virtual        # virtual (the simulated drives) | socketcan (a real cell)
    channel: can0             # socketcan device; for virtual only the name in the CAN log
    bitrate: 1000000          # bit/s
    simulate: true            # the simulated drives on the motor core's own bus (interface: virtual)
    motor_rate_hz: 500        # SYNC rate = trajectory_node's motor_rate_hz
    crank_ab:                 # theta1, crank AB
      node_id: 1
      counts_per_rev: 10000   # encoder counts per motor turn
      gear_ratio: 10.0        # motor turns per crank turn (config/servo.yaml: the 10:1 planetary)
      direction: 1            # +1: counts grow with theta; -1: mounted the other way
      zero_offset: 0          # drive count at theta = 0 (from the calibration at the key point P)
      position_min: -1000000.0  # rad; the cranks turn fully, so no travel limit by default
      position_max: 1000000.0
    crank_fe:                 # theta5, crank FE
      node_id: 2
      counts_per_rev: 10000
      gear_ratio: 10.0
      direction: 1
      zero_offset: 0
      position_min: -1000000.0
      position_max: 1000000.0
    max_velocity: 10.0        # rad/s: setpoints above never reach the bus (= trajectory_node's caps)
    max_acceleration: 150.0   # rad/s^2
    quick_stop_deceleration: 80.0  # rad/s^2, written to 0x6085: twice the moves' braking (move_max_acceleration)
    watchdog_s: 0.2           # no fresh setpoint for this long while following: fault, stop both. Above
                              # trajectory_node's lookahead_s (0.1) + starve_grace_s (0.04): a stall the
                              # look-ahead covers does not stop the cell (the node default 0.1 suits its
                              # default 0.02 s look-ahead)
    following_error_limit: 0.2  # rad; also the drives' 0x6065 window
    heartbeat_period_s: 0.1   # drives' producer heartbeat (0x1017)
    heartbeat_timeout_s: 0.35 # a heartbeat older than this: fault
    feedback_timeout_s: 0.05  # no TPDO for this long: fault
    rearm_tolerance: 0.02     # rad: after ready/recover, follow only a stream starting this close
    # can_log_file (every frame; .log candump | .asc | .blf; "" = off): packing_cell writes can.log in
    # the cell's log folder (--log-dir, by default /tmp/fivebar_packing/<namespace>-domain<D>/logs)
    eds_file: ""              # "" = config/hybrid_servo.eds
    joint_states_rate_hz: 125  # a margin over 100 Hz
    sim_lag_s: 0.004          # simulated drives' first-order following lag
    sim_load_file: paper_mechanism.yaml  # the simulated drives feel this mechanism's load under
                              # config/servo.yaml (torque held at the peak curve); "" = the lag alone
    starve_grace_s: 0.04      # past the look-ahead, carry on at the last velocity this long, then quick stop
