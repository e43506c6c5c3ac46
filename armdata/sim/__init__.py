"""The arm of the paper's Table 2 in MuJoCo: D-H kinematics, the generated MJCF scene, and physics helpers."""
