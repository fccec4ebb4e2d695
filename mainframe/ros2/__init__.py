"""ROS 2 for the city: ``udssc ros2 bridge`` (the Zenoh contract as ROS 2 topics, fleet commands as
ROS 2 services) and ``udssc record export --ros2`` (a recording as a ROS 2 bag).

An optional extra (``pip install 'udssc[ros2]'``): nothing in the car or the mainframe's core imports
this package, and only :mod:`mainframe.ros2.bridge` imports rclpy, inside its functions. The pure
parts (:mod:`names`, :mod:`messages`, :mod:`msgdefs`) need no ROS at all; :mod:`bag` needs
``mcap-ros2-support`` only. See ``docs/ros2.md``.
"""
