# The driver's intended manoeuvre, published on change and at 1 Hz. The code is an opaque
# categorical value, as in the R3 release's "decision" field (values 1..4 observed there).
std_msgs/Header header   # stamp: time the decision took effect; frame_id: base_link
int8 code
