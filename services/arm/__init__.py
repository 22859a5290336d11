"""The arm service: grasp actions [x, y, z, rz, d] on a Franka (real, or franky-sim's FR3) through franky."""
