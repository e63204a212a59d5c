"""The raw log contract (SPEC section 3): topics, point layout, ROS 2 messages, the MCAP writer."""
