# One true vehicle box and its motion (simulator ground truth), in base_link
# (x forward, y left, z up, origin on the ground under the rear axle centre).
int64 id                # stable vehicle identifier within the scenario
string vehicle_class    # car, suv or truck
bool parked             # static parked car (clutter, not moving traffic)
float64 x               # m, box centre
float64 y               # m, box centre
float64 z               # m, box centre height
float64 theta           # rad, box heading counter-clockwise from the ego's x axis
float64 v               # m/s, speed over ground
float64 ax              # m/s^2, longitudinal acceleration
float64 omega           # rad/s, yaw rate, counter-clockwise positive
float64 l               # m, box length
float64 w               # m, box width
float64 h               # m, box height
