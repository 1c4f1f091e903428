<?xml version="1.0" encoding="UTF-8"?>
<!-- SROS2 access policy of the packing cell: which node may publish, subscribe, serve and call
     what. For a full ROS 2 install with Fast DDS built with its security plugins; the PyPI
     Fast DDS has none (docs/security.md). Make the keystore and the enclaves' permissions with

       ros2 security create_keystore keys
       ros2 security create_permission keys <enclave> config/sros2_policy.xml   (each enclave)

     and start each process with ROS_SECURITY_KEYSTORE=keys ROS_SECURITY_ENABLE=true
     ROS_SECURITY_STRATEGY=Enforce and its enclave (the enclave option of ros-args). The three nodes' entries
     are checked against what the nodes really create (test/ros/test_interfaces_doc.py); every
     name is fully qualified, with the default namespace /fivebar. -->
<policy version="0.2.0">
  <enclaves>
    <!-- the mechanism and the crank profiles; resynthesis on request -->
    <enclave path="/fivebar/synthesis_node">
      <profiles>
        <profile ns="/fivebar" node="synthesis_node">
          <topics publish="ALLOW">
            <topic>/fivebar/crank_profile</topic>
            <topic>/fivebar/mechanism</topic>
            <topic>/fivebar/synthesis/progress</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
          </topics>
          <services reply="ALLOW">
            <service>/fivebar/synthesis/cancel</service>
            <service>/fivebar/synthesis/resynthesize</service>
            <service>/fivebar/synthesis_node/describe_parameters</service>
            <service>/fivebar/synthesis_node/get_parameter_types</service>
            <service>/fivebar/synthesis_node/get_parameters</service>
            <service>/fivebar/synthesis_node/get_type_description</service>
            <service>/fivebar/synthesis_node/list_parameters</service>
            <service>/fivebar/synthesis_node/set_parameters</service>
            <service>/fivebar/synthesis_node/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- the one commander of the drives: the setpoint stream and the cycle -->
    <enclave path="/fivebar/trajectory_node">
      <profiles>
        <profile ns="/fivebar" node="trajectory_node">
          <topics publish="ALLOW">
            <topic>/fivebar/cycle_event</topic>
            <topic>/fivebar/cycle_state</topic>
            <topic>/fivebar/joint_trajectory</topic>
            <topic>/fivebar/joint_trajectory/decimated</topic>
            <topic>/fivebar/markers</topic>
            <topic>/fivebar/suction</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/fivebar/can_bridge/state</topic>
            <topic>/fivebar/crank_profile</topic>
            <topic>/fivebar/joint_states</topic>
            <topic>/fivebar/mechanism</topic>
          </topics>
          <services reply="ALLOW">
            <service>/fivebar/trajectory/resume</service>
            <service>/fivebar/trajectory/start</service>
            <service>/fivebar/trajectory/stop</service>
            <service>/fivebar/trajectory_node/describe_parameters</service>
            <service>/fivebar/trajectory_node/get_parameter_types</service>
            <service>/fivebar/trajectory_node/get_parameters</service>
            <service>/fivebar/trajectory_node/get_type_description</service>
            <service>/fivebar/trajectory_node/list_parameters</service>
            <service>/fivebar/trajectory_node/set_parameters</service>
            <service>/fivebar/trajectory_node/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- the CAN bridge: the only node that commands the drives on the bus -->
    <enclave path="/fivebar/can_bridge_node">
      <profiles>
        <profile ns="/fivebar" node="can_bridge_node">
          <topics publish="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/fivebar/can_bridge/state</topic>
            <topic>/fivebar/can_bridge_node/transition_event</topic>
            <topic>/fivebar/joint_states</topic>
            <topic>/parameter_events</topic>
            <topic>/rosout</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/fivebar/joint_trajectory</topic>
          </topics>
          <services reply="ALLOW">
            <service>/fivebar/can_bridge/recover</service>
            <service>/fivebar/can_bridge_node/change_state</service>
            <service>/fivebar/can_bridge_node/describe_parameters</service>
            <service>/fivebar/can_bridge_node/get_available_states</service>
            <service>/fivebar/can_bridge_node/get_available_transitions</service>
            <service>/fivebar/can_bridge_node/get_parameter_types</service>
            <service>/fivebar/can_bridge_node/get_parameters</service>
            <service>/fivebar/can_bridge_node/get_state</service>
            <service>/fivebar/can_bridge_node/get_transition_graph</service>
            <service>/fivebar/can_bridge_node/get_type_description</service>
            <service>/fivebar/can_bridge_node/list_parameters</service>
            <service>/fivebar/can_bridge_node/set_parameters</service>
            <service>/fivebar/can_bridge_node/set_parameters_atomically</service>
            <service>/fivebar/sim/crank_ab/fault</service>
            <service>/fivebar/sim/crank_fe/fault</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- packing_cell: starts the nodes, makes the bridge's lifecycle transitions, stops the motion at the end, and in simulation recovers a stream stall and swaps a full crate -->
    <enclave path="/packing_cell">
      <profiles>
        <profile ns="/" node="packing_cell">
          <topics publish="ALLOW">
            <topic>/rosout</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/fivebar/can_bridge/state</topic>
            <topic>/fivebar/can_bridge_node/transition_event</topic>
            <topic>/fivebar/crank_profile</topic>
            <topic>/fivebar/cycle_event</topic>
            <topic>/fivebar/cycle_state</topic>
            <topic>/fivebar/mechanism</topic>
            <topic>/fivebar/suction</topic>
            <topic>/fivebar/synthesis/progress</topic>
          </topics>
          <services request="ALLOW">
            <service>/fivebar/can_bridge/recover</service>
            <service>/fivebar/can_bridge_node/change_state</service>
            <service>/fivebar/can_bridge_node/get_state</service>
            <service>/fivebar/trajectory/resume</service>
            <service>/fivebar/trajectory/stop</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- the operator page: the buttons are these services and nothing more -->
    <enclave path="/fivebar_web">
      <profiles>
        <profile ns="/" node="fivebar_web">
          <topics publish="ALLOW">
            <topic>/rosout</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/fivebar/can_bridge/state</topic>
            <topic>/fivebar/crank_profile</topic>
            <topic>/fivebar/cycle_event</topic>
            <topic>/fivebar/cycle_state</topic>
            <topic>/fivebar/joint_states</topic>
            <topic>/fivebar/joint_trajectory/decimated</topic>
            <topic>/fivebar/mechanism</topic>
            <topic>/fivebar/suction</topic>
            <topic>/fivebar/synthesis/progress</topic>
          </topics>
          <services request="ALLOW">
            <service>/fivebar/can_bridge/recover</service>
            <service>/fivebar/trajectory/resume</service>
            <service>/fivebar/trajectory/start</service>
            <service>/fivebar/trajectory/stop</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- fivebar-monitor: watches, commands nothing -->
    <enclave path="/fivebar_monitor">
      <profiles>
        <profile ns="/" node="fivebar_monitor">
          <topics publish="ALLOW">
            <topic>/rosout</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/fivebar/can_bridge/state</topic>
            <topic>/fivebar/crank_profile</topic>
            <topic>/fivebar/cycle_event</topic>
            <topic>/fivebar/cycle_state</topic>
            <topic>/fivebar/joint_states</topic>
            <topic>/fivebar/joint_trajectory</topic>
            <topic>/fivebar/markers</topic>
            <topic>/fivebar/mechanism</topic>
            <topic>/fivebar/suction</topic>
            <topic>/fivebar/synthesis/progress</topic>
          </topics>
        </profile>
      </profiles>
    </enclave>
    <!-- fivebar-record: records, commands nothing -->
    <enclave path="/fivebar_record">
      <profiles>
        <profile ns="/" node="fivebar_record">
          <topics publish="ALLOW">
            <topic>/rosout</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/fivebar/can_bridge/state</topic>
            <topic>/fivebar/crank_profile</topic>
            <topic>/fivebar/cycle_event</topic>
            <topic>/fivebar/cycle_state</topic>
            <topic>/fivebar/joint_states</topic>
            <topic>/fivebar/joint_trajectory</topic>
            <topic>/fivebar/joint_trajectory/decimated</topic>
            <topic>/fivebar/mechanism</topic>
            <topic>/fivebar/suction</topic>
          </topics>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
