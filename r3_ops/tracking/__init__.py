"""Object lists to tracks: the EKF tracker and tracking quality."""
