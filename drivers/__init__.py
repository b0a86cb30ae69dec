"""Real device drivers (imported as ``pbhw.drivers``): Franka, finger camera, Azure Kinect,
and the sensor board over serial and CAN."""
