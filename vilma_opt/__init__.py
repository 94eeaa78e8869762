"""vilma-opt: intrinsic localization of a 2D laser scanner rolling inside a wheel (VILMA).

The scanner's rotation angle theta(t) is recovered from the scan data alone, so a capture turns
into a 3D point cloud with no IMU and no odometry. See the README for the commands.
"""

__version__ = "0.1.0"
