"""The sensor simulation: the Kinect-like depth model, the IMU model, a clip's placement in front of the camera and the synthetic rig."""
