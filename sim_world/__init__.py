"""The world side: kinematics, ground truth, the single-process engine, recording."""
