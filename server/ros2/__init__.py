"""ROS 2 robots on the coach fabric: the driver (``dmp-coach ros2``, docs/ros2.md).

``driver.Ros2Driver`` is a robot on the coach fabric exactly like the simulator (the ``robot``
identity, its liveliness token, info queryable, states and command checks) and a ROS 2 node on
rmw_zenoh (``server.rmw_zenoh``): it turns ``sensor_msgs/msg/JointState`` into the robot's
states and the service's commands into a forward_command_controller's
``std_msgs/msg/Float64MultiArray``. ``link.LinkStats`` counts what it drops, by cause;
``joints`` matches joint names; ``model`` builds the robot model from a URDF file or the
``robot_description`` topic.
"""
