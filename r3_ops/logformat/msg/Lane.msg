# One cubic lane model from the lane sensor (Mobileye), in base_link:
# Z = c3 X^3 + c2 X^2 + c1 X + c0, with X the distance ahead (m) and Z the lateral offset (m, left
# positive). Same meaning as one entry of the R3 release's "lanes" list.
float64 c0   # m
float64 c1   # 1 (m/m)
float64 c2   # 1/m
float64 c3   # 1/m^2
