"""Hardware adapters of the real cell: UR5e (ur_rtde), Weiss WSG50 (GCL over TCP) and a
Nordbo NRS-6050 F/T sensor (TCP stream). Each is a context manager whose ``finally``
leaves the device safe (arm stopped, fingers open, streams stopped) and closes it."""
