# The lane sensor's four cubic lane models at one instant (15 Hz). lanes[0] and lanes[1] are the
# ego lane's boundaries in most frames, so the ego's lane deviation is (lanes[0].c0 + lanes[1].c0) / 2.
std_msgs/Header header   # stamp: measurement time; frame_id: base_link
Lane[] lanes             # always 4 entries
