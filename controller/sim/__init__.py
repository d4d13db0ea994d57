"""The simulated robot, participant and workpiece (the plant), in-process and as a UDP peer.
Whole simulated studies and their calibration are offline research: `analysis.study`."""
