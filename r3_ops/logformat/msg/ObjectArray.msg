# Simulator ground truth at one instant (10 Hz): every vehicle box, and labelled non-vehicles
# within 50 m; never read by perception.
std_msgs/Header header   # stamp: the front-left sweep time it belongs to; frame_id: base_link
Object[] objects
