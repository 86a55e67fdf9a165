"""rmw_zenoh's wire in pure Python: ROS 2 nodes on a zenoh session, no ROS 2 installed.

``messages`` (CDR codec of JointState, Float64MultiArray, String; type names and hashes),
``attachment`` (the per-sample attachment), ``graph`` (topic names, data keys, liveliness
tokens, QoS strings, GIDs), ``node`` (:class:`~server.rmw_zenoh.node.Ros2Node`). It imports
only zenoh, numpy and xxhash; docs/ros2.md, "The wire (rmw_zenoh)".
"""
