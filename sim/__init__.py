"""The simulated bench: scenes with ground truth and device simulators on the real wires."""
