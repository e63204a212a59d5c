# One true object box and its motion (simulator ground truth), in base_link
# (x forward, y left, z up, origin on the ground under the rear axle centre).
int64 id                # stable object identifier within the scenario
string vehicle_class    # a vehicle: car, suv, van, pickup, bus, articulated_bus, truck, semi_trailer
# (vehicle_class, continued: or a labelled non-vehicle: pedestrian, cyclist, bollard, bike_rack,
#  barrier, sign, wall, pole, tree)
bool parked             # static: a parked vehicle or street furniture (not moving)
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
