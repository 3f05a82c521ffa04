"""The ROS 2 bridge service and a stand-in Jackal on ROS 2 (see :mod:`.main`)."""
