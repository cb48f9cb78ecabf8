"""reach_ros: the ROS layer every node and the command line's live client share.

QoS profiles, parameters declared from settings dataclasses, message <-> numpy conversions and the
node runner (convert), several nodes in one process (compose), the command line's client node
(ros_client).  Importing the package, compose or ros_client needs no ROS (rclpy is imported where
a node or a client is made); convert imports rclpy.
"""
