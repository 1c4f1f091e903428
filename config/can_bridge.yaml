# Parameters of can_bridge_node (ros2 run fivebar_packing can_bridge_node --ros-args --params-file ...).
# Units: rad, rad/s, rad/s^2, s, Hz; write doubles with a decimal point (ROS types are strict).
# Simulation (default here): simulated CiA 402 drives on the motor core's own in-process bus.
# Real cell: simulate: false, interface: socketcan, channel: can0 (1 Mbit/s), and the calibration.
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
    watchdog_s: 0.1           # no fresh setpoint for this long while following: fault, stop both
    following_error_limit: 0.2  # rad; also the drives' 0x6065 window
    heartbeat_period_s: 0.1   # drives' producer heartbeat (0x1017)
    heartbeat_timeout_s: 0.35 # a heartbeat older than this: fault
    feedback_timeout_s: 0.05  # no TPDO for this long: fault
    rearm_tolerance: 0.02     # rad: after ready/recover, follow only a stream starting this close
    can_log_file: ""          # e.g. /tmp/fivebar_can.log (.log candump | .asc | .blf); "" = off
    eds_file: ""              # "" = config/hybrid_servo.eds
    joint_states_rate_hz: 125  # a margin over 100 Hz
    sim_lag_s: 0.004          # simulated drives' first-order following lag
    sim_load_file: paper_mechanism.yaml  # the simulated drives feel this mechanism's load under
                              # config/servo.yaml (torque held at the peak curve); "" = the lag alone
    starve_grace_s: 0.04      # past the look-ahead, carry on at the last velocity this long, then quick stop
